use super::*;
use crate::rng::{fill_uniform, rng_for};
use candle_core::{Device, Var};

fn rand_vec(seed: u64, n: usize) -> Vec<f32> {
    let mut rng = rng_for(seed, 11);
    let mut v = vec![0f32; n];
    fill_uniform(&mut rng, -1.0, 1.0, &mut v);
    v
}

fn rand_var(seed: u64, dims: &[usize]) -> Var {
    let v = rand_vec(seed, dims.iter().product());
    Var::from_tensor(&Tensor::from_vec(v, dims, &Device::Cpu).unwrap()).unwrap()
}

fn unfused(x: &Tensor, w: &Tensor, b: &Tensor, relu: bool) -> Tensor {
    // candle's batched matmul needs matching ranks: broadcast a shared operand.
    let (x, w) = match (x.rank(), w.rank()) {
        (2, 3) => (
            x.unsqueeze(0)
                .unwrap()
                .broadcast_as((w.dim(0).unwrap(), x.dim(0).unwrap(), x.dim(1).unwrap()))
                .unwrap(),
            w.clone(),
        ),
        (3, 2) => (
            x.clone(),
            w.unsqueeze(0)
                .unwrap()
                .broadcast_as((x.dim(0).unwrap(), w.dim(0).unwrap(), w.dim(1).unwrap()))
                .unwrap(),
        ),
        _ => (x.clone(), w.clone()),
    };
    let y = x
        .contiguous()
        .unwrap()
        .matmul(&w.contiguous().unwrap())
        .unwrap()
        .broadcast_add(b)
        .unwrap();
    if relu {
        y.relu().unwrap()
    } else {
        y
    }
}

/// Max |a - b| / max(1, max |b|): relative to the scale of the reference.
fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
    let scale = b.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
    let diff = a
        .iter()
        .zip(&b)
        .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
    diff / scale
}

/// (x dims, w dims, b dims)
fn cases() -> Vec<(Vec<usize>, Vec<usize>, Vec<usize>)> {
    vec![
        (vec![5, 3], vec![3, 4], vec![4]),
        (vec![1, 3], vec![3, 1], vec![1]),
        (vec![7, 6], vec![6, 1], vec![1]),
        (vec![1, 8], vec![8, 5], vec![5]),
        (vec![64, 40], vec![40, 70], vec![70]),
        (vec![256, 256], vec![256, 256], vec![256]),
        (vec![301, 128], vec![128, 64], vec![64]),
        (vec![3, 5, 4], vec![3, 4, 6], vec![3, 1, 6]),
        (vec![2, 1, 4], vec![2, 4, 1], vec![2, 1, 1]),
        (vec![6, 33, 20], vec![6, 20, 1], vec![6, 1, 1]),
        (vec![9, 5], vec![4, 5, 7], vec![4, 1, 7]),
        (vec![1, 5], vec![3, 5, 2], vec![3, 1, 2]),
        (vec![3, 9, 5], vec![5, 7], vec![7]),
        (vec![2, 9, 5], vec![2, 5, 7], vec![7]),
    ]
}

#[test]
fn forward_matches_unfused() {
    for (i, (xd, wd, bd)) in cases().into_iter().enumerate() {
        let s = 10 * i as u64;
        let (x, w, b) = (rand_var(s, &xd), rand_var(s + 1, &wd), rand_var(s + 2, &bd));
        for relu in [false, true] {
            let y = linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), relu).unwrap();
            let r = unfused(x.as_tensor(), w.as_tensor(), b.as_tensor(), relu);
            let e = rel_err(&y, &r);
            assert!(e < 1e-5, "case {i} relu {relu}: rel err {e}");
            if relu {
                let v: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
                assert!(v.iter().all(|&v| v >= 0.0));
            }
        }
    }
}

#[test]
fn forward_accepts_strided_inputs() {
    let x = rand_var(1, &[4, 6]);
    let w = rand_var(2, &[5, 6]);
    let b = rand_var(3, &[5]);
    let wt = w.as_tensor().t().unwrap();
    assert!(!wt.is_contiguous());
    let y = linear(x.as_tensor(), &wt, b.as_tensor(), true).unwrap();
    let r = unfused(x.as_tensor(), &wt, b.as_tensor(), true);
    assert!(rel_err(&y, &r) < 1e-5);
}

#[test]
fn rejects_bad_shapes_and_dtypes() {
    let x = rand_var(1, &[4, 6]);
    let w = rand_var(2, &[5, 6]);
    let b = rand_var(3, &[6]);
    assert!(linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), false).is_err());
    let w = rand_var(2, &[6, 5]);
    assert!(linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), false).is_err());
    let b = rand_var(3, &[5]);
    let x64 = x.as_tensor().to_dtype(DType::F64).unwrap();
    assert!(linear(&x64, w.as_tensor(), b.as_tensor(), false).is_err());
    assert!(linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), false).is_ok());
}

#[test]
fn gradients_match_unfused() {
    for (i, (xd, wd, bd)) in cases().into_iter().enumerate() {
        let s = 100 + 10 * i as u64;
        let (x, w, b) = (rand_var(s, &xd), rand_var(s + 1, &wd), rand_var(s + 2, &bd));
        for relu in [false, true] {
            let y = linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), relu).unwrap();
            let r =
                Tensor::from_vec(rand_vec(s + 3, y.elem_count()), y.shape(), &Device::Cpu).unwrap();
            let g1 = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let y2 = unfused(x.as_tensor(), w.as_tensor(), b.as_tensor(), relu);
            let g2 = (&y2 * &r).unwrap().sum_all().unwrap().backward().unwrap();
            for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
                let a = g1.get(v.as_tensor()).unwrap();
                let e = g2.get(v.as_tensor()).unwrap();
                assert!(!a.track_op(), "grad of {name} must be a plain tensor");
                let err = rel_err(a, e);
                assert!(err < 1e-4, "case {i} relu {relu} d{name}: rel err {err}");
            }
        }
    }
}

#[test]
fn gradients_of_non_contiguous_upstream() {
    // mean_all's backward hands a broadcast (stride 0) gradient to the op.
    let (x, w, b) = (
        rand_var(1, &[6, 4]),
        rand_var(2, &[4, 3]),
        rand_var(3, &[3]),
    );
    let y = linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), true).unwrap();
    let g1 = y.mean_all().unwrap().backward().unwrap();
    let y2 = unfused(x.as_tensor(), w.as_tensor(), b.as_tensor(), true);
    let g2 = y2.mean_all().unwrap().backward().unwrap();
    for v in [&x, &w, &b] {
        assert!(
            rel_err(
                g1.get(v.as_tensor()).unwrap(),
                g2.get(v.as_tensor()).unwrap()
            ) < 1e-4
        );
    }
}

#[test]
fn untracked_input_gets_no_gradient() {
    let x = Tensor::from_vec(rand_vec(1, 12), (3, 4), &Device::Cpu).unwrap();
    let (w, b) = (rand_var(2, &[4, 2]), rand_var(3, &[2]));
    let y = linear(&x, w.as_tensor(), b.as_tensor(), false).unwrap();
    let g = y.sum_all().unwrap().backward().unwrap();
    assert!(g.get(&x).is_none());
    // d sum(x w + b) / db = rows.
    let db: Vec<f32> = g.get(b.as_tensor()).unwrap().to_vec1().unwrap();
    assert_eq!(db, vec![3.0, 3.0]);
}

/// The unfused reference of `Mlp::forward`.
fn mlp_unfused(net: &crate::nn::Mlp, x: &Tensor) -> Tensor {
    let mut h = x.clone();
    for (i, l) in net.layers.iter().enumerate() {
        h = h
            .matmul(l.w.as_tensor())
            .unwrap()
            .broadcast_add(l.b.as_tensor())
            .unwrap();
        if i + 1 < net.layers.len() {
            h = h.relu().unwrap();
        }
    }
    h
}

/// The unfused reference of `EnsembleMlp::forward`.
fn ens_unfused(net: &crate::nn::EnsembleMlp, x: &Tensor) -> Tensor {
    let (n, din) = x.dims2().unwrap();
    let mut h = x
        .unsqueeze(0)
        .unwrap()
        .broadcast_as((net.members(), n, din))
        .unwrap()
        .contiguous()
        .unwrap();
    for (i, (w, b)) in net.ws.iter().zip(&net.bs).enumerate() {
        h = h
            .matmul(w.as_tensor())
            .unwrap()
            .broadcast_add(b.as_tensor())
            .unwrap();
        if i + 1 < net.ws.len() {
            h = h.relu().unwrap();
        }
    }
    h
}

/// The fused `y1` and the unfused `y2` agree, and so do the gradients of `mean((y - t)^2)`
/// at every var of `vars` and at the input `x`.
fn assert_outputs_and_mse_grads_match(
    y1: &Tensor,
    y2: &Tensor,
    t: &Tensor,
    mut vars: Vec<Var>,
    x: &Var,
    what: &str,
) {
    assert!(rel_err(y1, y2) < 1e-5, "{what}: outputs differ");
    vars.push(x.clone());
    let grads = |y: &Tensor| {
        (y - t)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap()
            .backward()
            .unwrap()
    };
    let (g1, g2) = (grads(y1), grads(y2));
    for v in vars {
        let a = g1.get(v.as_tensor()).unwrap();
        let e = g2.get(v.as_tensor()).unwrap();
        let err = rel_err(a, e);
        assert!(err < 1e-4, "{what} var {:?}: rel err {err}", v.dims());
    }
}

#[test]
fn mlp_end_to_end_gradients_match() {
    let dev = Device::Cpu;
    let mut rng = rng_for(5, 1);
    for sizes in [vec![7, 16, 1], vec![30, 64, 64, 2]] {
        let what = format!("sizes {sizes:?}");
        let net = crate::nn::Mlp::new(&sizes, &mut rng, &dev).unwrap();
        let x = rand_var(9, &[33, sizes[0]]);
        let out = sizes[sizes.len() - 1];
        let t = Tensor::from_vec(rand_vec(10, 33 * out), (33, out), &dev).unwrap();
        let y1 = net.forward(x.as_tensor()).unwrap();
        let y2 = mlp_unfused(&net, x.as_tensor());
        assert_outputs_and_mse_grads_match(&y1, &y2, &t, net.vars(), &x, &what);
    }
}

#[test]
fn ensemble_end_to_end_gradients_match() {
    let dev = Device::Cpu;
    let mut rng = rng_for(6, 1);
    for (m, sizes) in [
        (1, vec![5, 8, 1]),
        (2, vec![30, 32, 1]),
        (6, vec![9, 24, 24, 1]),
    ] {
        let what = format!("m {m} sizes {sizes:?}");
        let net = crate::nn::EnsembleMlp::new(m, &sizes, &mut rng, &dev).unwrap();
        let x = rand_var(19, &[17, sizes[0]]);
        let t = Tensor::from_vec(rand_vec(20, m * 17), (m, 17, 1), &dev).unwrap();
        let y1 = net.forward(x.as_tensor()).unwrap();
        let y2 = ens_unfused(&net, x.as_tensor());
        assert_eq!(y1.dims(), &[m, 17, 1]);
        assert_outputs_and_mse_grads_match(&y1, &y2, &t, net.vars(), &x, &what);
    }
}

#[test]
fn actor_through_critic_gradient_matches() {
    // The actor's loss reaches the actor's weights through the critic's input.
    let dev = Device::Cpu;
    let mut rng = rng_for(8, 1);
    let actor = crate::nn::Mlp::new(&[6, 16, 2], &mut rng, &dev).unwrap();
    let critic = crate::nn::EnsembleMlp::new(2, &[8, 16, 1], &mut rng, &dev).unwrap();
    let obs = Tensor::from_vec(rand_vec(3, 10 * 6), (10, 6), &dev).unwrap();
    let fused = {
        let a = actor.forward(&obs).unwrap().tanh().unwrap();
        let q = critic
            .forward(&Tensor::cat(&[&obs, &a], 1).unwrap())
            .unwrap();
        q.get(0).unwrap().mean_all().unwrap().backward().unwrap()
    };
    let reference = {
        let a = mlp_unfused(&actor, &obs).tanh().unwrap();
        let q = ens_unfused(&critic, &Tensor::cat(&[&obs, &a], 1).unwrap());
        q.get(0).unwrap().mean_all().unwrap().backward().unwrap()
    };
    for v in actor.vars().iter().chain(critic.vars().iter()) {
        let err = rel_err(
            fused.get(v.as_tensor()).unwrap(),
            reference.get(v.as_tensor()).unwrap(),
        );
        assert!(err < 1e-4, "var {:?}: rel err {err}", v.dims());
    }
}

#[test]
fn polyak_inplace_matches_formula() {
    for n in [5usize, 3 * POLYAK_CHUNK + 7] {
        let t0 = rand_vec(1, n);
        let s0 = rand_vec(2, n);
        let t = Var::from_tensor(&Tensor::from_vec(t0.clone(), n, &Device::Cpu).unwrap()).unwrap();
        let s = Var::from_tensor(&Tensor::from_vec(s0.clone(), n, &Device::Cpu).unwrap()).unwrap();
        polyak_inplace(t.as_tensor(), s.as_tensor(), 0.25).unwrap();
        let got: Vec<f32> = t.as_tensor().to_vec1().unwrap();
        for i in 0..n {
            let want = 0.75 * t0[i] + 0.25 * s0[i];
            assert!(
                (got[i] - want).abs() < 1e-6,
                "element {i}: {} vs {want}",
                got[i]
            );
        }
        // The source is untouched.
        assert_eq!(s.as_tensor().to_vec1::<f32>().unwrap(), s0);
    }
    let a = rand_var(1, &[4]);
    let b = rand_var(2, &[5]);
    assert!(polyak_inplace(a.as_tensor(), b.as_tensor(), 0.5).is_err());
}
