use candle_core::Device;

use super::*;
use crate::nn::Mlp;
use crate::rng::rng_for;

const GAUSSIAN: PolicyHead = PolicyHead::Gaussian {
    log_std_min: LOG_STD_MIN,
    log_std_max: LOG_STD_MAX,
};

/// The deterministic and the Gaussian head, named, with their network outputs for a 2-d box.
const HEADS: [(&str, PolicyHead, usize); 2] = [
    ("deterministic", PolicyHead::Deterministic, 2),
    ("gaussian", GAUSSIAN, 4),
];

/// A policy on 3 observations acting in a 2-d box, with `outputs` network outputs.
fn policy(head: PolicyHead, outputs: usize) -> PolicySnapshot {
    let net = Mlp::new(&[3, 8, outputs], &mut rng_for(1, 1), &Device::Cpu)
        .unwrap()
        .to_host()
        .unwrap();
    PolicySnapshot {
        net,
        head,
        low: vec![-1.0, 0.0],
        high: vec![1.0, 4.0],
        obs_norm: None,
    }
}

fn obs(n: usize) -> Vec<f32> {
    (0..n * 3).map(|i| (i as f32 * 0.9).sin() * 3.0).collect()
}

fn in_box(p: &PolicySnapshot, a: &[f32]) -> bool {
    a.chunks(2).all(|r| {
        r.iter()
            .enumerate()
            .all(|(j, x)| p.low[j] <= *x && *x <= p.high[j])
    })
}

#[test]
fn rows_of_one_gathered_pass_answer_like_each_request_alone() {
    for (name, head, outputs) in HEADS {
        let p = policy(head, outputs);
        // Three requests of 1, 4 and 2 observations gathered into one pass of 7.
        let all = obs(7);
        let o = p.outputs(&all).unwrap();
        assert_eq!(o.rows(), 7);
        for (i, rows) in [0..1, 1..5, 5..7].into_iter().enumerate() {
            let mine = &all[rows.start * 3..rows.end * 3];
            let (mut alone, mut gathered) =
                (vec![0f32; rows.len() * 2], vec![0f32; rows.len() * 2]);
            p.act(mine, &mut alone).unwrap();
            p.act_rows(&o, rows.clone(), &mut gathered).unwrap();
            assert_close(&alone, &gathered, &format!("{name}: act of request {i}"));
            p.explore(mine, 0.3, &mut rng_for(9, i as u64), &mut alone)
                .unwrap();
            let mut rng = rng_for(9, i as u64);
            p.explore_rows(&o, rows.clone(), 0.3, &mut rng, &mut gathered)
                .unwrap();
            assert_close(
                &alone,
                &gathered,
                &format!("{name}: explore of request {i}"),
            );
        }
        let mut out = vec![0f32; 4];
        assert!(
            p.act_rows(&o, 6..8, &mut out).is_err(),
            "{name}: rows past the pass"
        );
        assert!(
            p.act_rows(&o, 0..3, &mut out).is_err(),
            "{name}: wrong output size"
        );
    }
}

/// Equal up to float summation order (a row's GEMM tile depends on the batch).
fn assert_close(a: &[f32], b: &[f32], what: &str) {
    for (x, y) in a.iter().zip(b) {
        assert!(
            (x - y).abs() <= 1e-5 * (1.0 + x.abs()),
            "{what}: {a:?} vs {b:?}"
        );
    }
}

#[test]
fn saturated_means_stay_inside_an_asymmetric_box() {
    // mid - half rounds 1 ulp below -7.312715 in f32: the mean must be clamped onto the box.
    let (l, h) = (-7.312715f32, 9.636112f32);
    let linear = ("linear gaussian", PolicyHead::LinearGaussian, 4);
    for (name, head, outputs) in HEADS.into_iter().chain([linear]) {
        let mut p = policy(head, outputs);
        (p.low, p.high) = (vec![l, l], vec![h, h]);
        let huge: Vec<f32> = (0..16 * 3)
            .map(|i| if i % 2 == 0 { 1e6 } else { -1e6 })
            .collect();
        let mut a = vec![0f32; 16 * 2];
        p.act(&huge, &mut a).unwrap();
        assert!(in_box(&p, &a), "{name}: {a:?}");
        let mut e = vec![0f32; 16 * 2];
        p.explore(&huge, 0.1, &mut rng_for(2, 2), &mut e).unwrap();
        assert!(in_box(&p, &e), "{name} explore: {e:?}");
    }
}

#[test]
fn a_head_says_how_many_outputs_it_reads() {
    assert_eq!(PolicyHead::Deterministic.outputs(3), 3);
    assert_eq!(GAUSSIAN.outputs(3), 6);
    assert!(!policy(PolicyHead::Deterministic, 2).is_stochastic());
    assert!(policy(GAUSSIAN, 4).is_stochastic());
}

#[test]
fn act_and_explore_fill_n_rows_inside_the_box_for_either_head() {
    for (name, head, outputs) in HEADS {
        let p = policy(head, outputs);
        let n = 5;
        let mut a = vec![f32::NAN; n * 2];
        p.act(&obs(n), &mut a).unwrap();
        assert!(in_box(&p, &a), "{name}: act left the box: {a:?}");
        let mut e = vec![f32::NAN; n * 2];
        p.explore(&obs(n), 0.5, &mut rng_for(2, 3), &mut e).unwrap();
        assert!(in_box(&p, &e), "{name}: explore left the box: {e:?}");
        assert_ne!(a, e, "{name}: exploration adds noise");
    }
}

#[test]
fn a_deterministic_head_explores_with_sigma_and_a_gaussian_with_its_own_std() {
    let det = policy(PolicyHead::Deterministic, 2);
    let mut mean = vec![0f32; 8];
    det.act(&obs(4), &mut mean).unwrap();
    let mut still = vec![0f32; 8];
    det.explore(&obs(4), 0.0, &mut rng_for(2, 3), &mut still)
        .unwrap();
    assert_eq!(still, mean, "deterministic: sigma 0 explores at the mean");

    let gauss = policy(GAUSSIAN, 4);
    let (mut a, mut b) = (vec![0f32; 8], vec![0f32; 8]);
    gauss
        .explore(&obs(4), 0.0, &mut rng_for(2, 3), &mut a)
        .unwrap();
    gauss
        .explore(&obs(4), 5.0, &mut rng_for(2, 3), &mut b)
        .unwrap();
    assert_eq!(a, b, "gaussian: sigma is not used");
    let mut m = vec![0f32; 8];
    gauss.act(&obs(4), &mut m).unwrap();
    assert_ne!(a, m, "gaussian: samples around the mean");
}

#[test]
fn mismatched_shapes_are_refused() {
    let cases: [(&str, PolicyHead, usize, usize, usize); 5] = [
        (
            "deterministic head on a 2 * act network",
            PolicyHead::Deterministic,
            4,
            6,
            4,
        ),
        ("gaussian head on an act network", GAUSSIAN, 2, 6, 4),
        (
            "observations not a multiple of obs_dim",
            PolicyHead::Deterministic,
            2,
            5,
            4,
        ),
        (
            "output buffer one short",
            PolicyHead::Deterministic,
            2,
            6,
            3,
        ),
        ("gaussian output buffer one long", GAUSSIAN, 4, 6, 5),
    ];
    for (name, head, outputs, obs_len, out_len) in cases {
        let p = policy(head, outputs);
        let o = obs(2)[..obs_len].to_vec();
        let mut out = vec![0f32; out_len];
        assert!(p.act(&o, &mut out).is_err(), "{name}: act accepted");
        assert!(
            p.explore(&o, 0.1, &mut rng_for(0, 0), &mut out).is_err(),
            "{name}: explore accepted"
        );
    }
}
