//! The anchor-evaluation hot path alone: one 256x256 MLP on B x 65 = 16,640 state-action rows
//! (paper sizes), and one 64x64 MLP on 128 x 33 = 4,224 rows (the built-in tasks' sizes),
//! through candle's layer-by-layer forward and through the fused, chunked
//! [`HostMlp::forward_split`]. Prints GFLOP/s of each.
//!
//! `cargo bench -p uspc-core --bench anchor_eval`

use std::time::Instant;

use candle_core::{Device, Tensor};
use uspc_core::nn::Mlp;
use uspc_core::rng::{fill_uniform, rng_for};

fn main() -> uspc_core::Result<()> {
    uspc_runtime::init();
    // (name, B, anchors per state, obs, act, hidden)
    for shape in [("paper", 256, 65, 28, 2, 256), ("small", 128, 33, 7, 2, 64)] {
        measure(shape)?;
    }
    Ok(())
}

fn measure(
    (shape, b, a, od, ad, h): (&str, usize, usize, usize, usize, usize),
) -> uspc_core::Result<()> {
    let rows = b * a;
    let mut rng = rng_for(0, 0);
    let net = Mlp::new(&[od + ad, h, h, 1], &mut rng, &Device::Cpu)?;
    let host = net.to_host()?;
    let mut obs = vec![0f32; b * od];
    let mut act = vec![0f32; rows * ad];
    fill_uniform(&mut rng, -1.0, 1.0, &mut obs);
    fill_uniform(&mut rng, -1.0, 1.0, &mut act);
    let idx: Vec<u32> = (0..rows).map(|r| (r / a) as u32).collect();
    // Full input rows for the candle path.
    let mut x = Vec::with_capacity(rows * (od + ad));
    for r in 0..rows {
        x.extend_from_slice(&obs[(r / a) * od..(r / a + 1) * od]);
        x.extend_from_slice(&act[r * ad..(r + 1) * ad]);
    }
    let xt = Tensor::from_vec(x, (rows, od + ad), &Device::Cpu)?;
    let flops = 2.0 * rows as f64 * host.macs_per_row() as f64;
    let reps = if h >= 256 { 20 } else { 200 };
    let mut out = vec![0f32; rows];
    for (name, f) in [
        (
            "candle forward",
            &mut |_: &mut Vec<f32>| -> uspc_core::Result<()> {
                let y = net.forward(&xt)?;
                std::hint::black_box(y.flatten_all()?.to_vec1::<f32>()?);
                Ok(())
            } as &mut dyn FnMut(&mut Vec<f32>) -> uspc_core::Result<()>,
        ),
        ("host forward_split", &mut |out: &mut Vec<f32>| {
            let part = host.state_part(&obs, b)?;
            host.forward_split(&part, &idx, &act, out)
        }),
    ] {
        f(&mut out)?;
        let t = Instant::now();
        for _ in 0..reps {
            f(&mut out)?;
        }
        let s = t.elapsed().as_secs_f64() / reps as f64;
        println!(
            "{shape:<6} {name:<20} {:>7.2} ms  {:>6.1} GFLOP/s (full-input FLOPs {:.2} G)",
            1e3 * s,
            flops / 1e9 / s,
            flops / 1e9
        );
    }
    Ok(())
}
