//! Algorithm 1's target against the paper's stated bounds (Theorem 1) and its limits, with
//! analytic ensemble members whose action-Lipschitz constant is known.

use proptest::prelude::*;
use uspc_core::nn::ensemble_stats_host;
use uspc_core::rng::rng_for;
use uspc_core::ssn::{sample_anchors, targets, AnchorSpec, Corners, SsnTargets, TargetParams};

const D: usize = 2;

/// Member m at (s, a): c_m(s) + alpha_m * sin(w_m . a + phi_m s). Its action-Lipschitz
/// constant is alpha_m * |w_m| <= lip, so the ensemble mean is lip-Lipschitz too: the
/// premise of Theorem 1.
#[derive(Debug, Clone)]
struct Members {
    c: Vec<f32>,
    alpha: Vec<f32>,
    w: Vec<[f32; D]>,
    phi: Vec<f32>,
}

impl Members {
    fn new(m: usize, lip: f32, seed: u64) -> Self {
        let mut r = rng_for(seed, 9);
        let mut u = |lo: f32, hi: f32| -> f32 {
            let mut x = [0f32];
            uspc_core::rng::fill_uniform(&mut r, lo, hi, &mut x);
            x[0]
        };
        let mut me = Self {
            c: vec![],
            alpha: vec![],
            w: vec![],
            phi: vec![],
        };
        for _ in 0..m {
            let w = [u(-3.0, 3.0), u(-3.0, 3.0)];
            let norm = (w[0] * w[0] + w[1] * w[1]).sqrt().max(1e-3);
            me.c.push(u(0.0, 2.0));
            me.alpha.push(u(0.1, 1.0) * lip / norm);
            me.w.push(w);
            me.phi.push(u(-1.0, 1.0));
        }
        me
    }

    fn value(&self, m: usize, s: f32, a: &[f32]) -> f32 {
        self.c[m] * (1.0 + 0.1 * s)
            + self.alpha[m] * (self.w[m][0] * a[0] + self.w[m][1] * a[1] + self.phi[m] * s).sin()
    }

    fn stats(&self, s: f32, a: &[f32], beta: f32, eps: f32) -> (f32, f32, f32) {
        ensemble_stats_host((0..self.c.len()).map(|m| self.value(m, s, a)), beta, eps)
    }
}

struct Case {
    b: usize,
    a: usize,
    states: Vec<f32>,
    anchors: Vec<f32>,
    s_target: Vec<f32>,
}

fn spec(k: usize, sigma: f32) -> AnchorSpec {
    AnchorSpec {
        low: vec![-1.0; D],
        high: vec![1.0; D],
        local_sigma: vec![sigma; D],
        k_loc: k,
        k_glob: k,
    }
}

fn case(seed: u64, b: usize, k: usize, unsafe_frac: f32) -> Case {
    let mut rng = rng_for(seed, 1);
    let mut query = vec![0f32; b * D];
    let mut policy = vec![0f32; b * D];
    uspc_core::rng::fill_uniform(&mut rng, -1.0, 1.0, &mut query);
    uspc_core::rng::fill_uniform(&mut rng, -1.0, 1.0, &mut policy);
    anchored(rng, &spec(k, 0.3), &query, &policy, unsafe_frac)
}

/// Anchors for `query` around `policy`, random states, and an arbitrary S_target: each
/// anchor is unsafe (value 1 > h = 0.5) with probability `unsafe_frac`.
fn anchored(
    mut rng: uspc_core::rng::CoreRng,
    spec: &AnchorSpec,
    query: &[f32],
    policy: &[f32],
    unsafe_frac: f32,
) -> Case {
    let b = query.len() / D;
    let mut anchors = Vec::new();
    sample_anchors(&mut rng, spec, query, policy, &mut anchors).unwrap();
    let a = spec.per_query();
    let mut states = vec![0f32; b];
    uspc_core::rng::fill_uniform(&mut rng, -1.0, 1.0, &mut states);
    let mut s_target = vec![0f32; b * a];
    uspc_core::rng::fill_uniform(&mut rng, 0.0, 1.0, &mut s_target);
    for v in &mut s_target {
        *v = if *v < unsafe_frac { 1.0 } else { 0.0 };
    }
    Case {
        b,
        a,
        states,
        anchors,
        s_target,
    }
}

/// The parameters of every test here: `h_q = 0.5` and `eps = 1e-3`.
fn params(lipschitz: f32, beta: f32) -> TargetParams {
    TargetParams {
        h_q: 0.5,
        lipschitz,
        beta,
        eps: 1e-3,
    }
}

/// Marks every query (anchor 0) safe.
fn make_queries_safe(c: &mut Case) {
    for i in 0..c.b {
        c.s_target[i * c.a] = 0.0;
    }
}

/// `m` members of Lipschitz constant 1 and a case of `b` queries with 8 anchors each, both
/// drawn from `seed`.
fn members_and_case(m: usize, seed: u64, b: usize, unsafe_frac: f32) -> (Members, Case) {
    (Members::new(m, 1.0, seed), case(seed, b, 8, unsafe_frac))
}

/// Every target is the ensemble's UCB at its query itself, within `tol`.
fn assert_query_ucb(t: &SsnTargets, c: &Case, members: &Members, p: &TargetParams, tol: f32) {
    for i in 0..c.b {
        let ucb = members.stats(c.states[i], anchor(c, i, 0), p.beta, p.eps).2;
        assert!((t.y[i] - ucb).abs() < tol, "query {i}: {} vs {ucb}", t.y[i]);
    }
}

fn run(c: &Case, members: &Members, p: &TargetParams) -> SsnTargets {
    let m = members.c.len();
    targets(c.b, c.a, &c.anchors, &c.s_target, p, m, |rows, out| {
        let n = rows.len();
        for (r, &row) in rows.iter().enumerate() {
            let row = row as usize;
            let s = c.states[row / c.a];
            for mm in 0..m {
                out[mm * n + r] = members.value(mm, s, &c.anchors[row * D..row * D + D]);
            }
        }
        Ok(())
    })
    .unwrap()
}

/// `run` with `params(lipschitz, beta)`, which it returns too.
fn run_with(c: &Case, members: &Members, lipschitz: f32, beta: f32) -> (TargetParams, SsnTargets) {
    let p = params(lipschitz, beta);
    let t = run(c, members, &p);
    (p, t)
}

fn anchor(c: &Case, i: usize, j: usize) -> &[f32] {
    let r = i * c.a + j;
    &c.anchors[r * D..r * D + D]
}

fn safe(c: &Case, i: usize, j: usize, h: f32) -> bool {
    c.s_target[i * c.a + j] <= h
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// Theorem 1: Q_mean(s,a) + min_safe beta*sigma(s,a') <= y(s,a), and y <= UCB(s,a) when the
    /// query itself is safe.
    #[test]
    fn theorem1_bounds(seed in 0u64..10_000, m in 2usize..8, lip in 0.1f32..5.0, beta in 0.0f32..4.0, unsafe_frac in 0.0f32..0.9) {
        let members = Members::new(m, lip, seed);
        let c = case(seed, 16, 6, unsafe_frac);
        let p = params(lip, beta);
        let t = run(&c, &members, &p);
        for i in 0..c.b {
            let s = c.states[i];
            let q = anchor(&c, i, 0);
            let (mean_q, _, ucb_q) = members.stats(s, q, beta, p.eps);
            let safe_sigmas: Vec<f32> = (0..c.a)
                .filter(|&j| safe(&c, i, j, p.h_q))
                .map(|j| members.stats(s, anchor(&c, i, j), beta, p.eps).1)
                .collect();
            let tol = 1e-4 * (1.0 + t.y[i].abs());
            if let Some(min_sigma) = safe_sigmas.iter().cloned().reduce(f32::min) {
                prop_assert!(mean_q + beta * min_sigma <= t.y[i] + tol,
                    "lower bound: {} + {}*{} > {}", mean_q, beta, min_sigma, t.y[i]);
            } else {
                prop_assert!((t.y[i] - ucb_q).abs() <= tol, "fallback must be UCB(s,a)");
            }
            if safe(&c, i, 0, p.h_q) {
                prop_assert!(t.y[i] <= ucb_q + tol, "upper bound: {} > UCB {}", t.y[i], ucb_q);
            }
        }
    }

    /// Every anchor lies in the action box and anchor 0 is the (clamped) query.
    #[test]
    fn anchors_within_bounds(seed in 0u64..10_000, sigma in 0.0f32..5.0, k_loc in 0usize..20, k_glob in 0usize..20) {
        let spec = AnchorSpec { low: vec![-1.0, 0.0], high: vec![1.0, 3.0], local_sigma: vec![sigma, sigma], k_loc, k_glob };
        let mut rng = rng_for(seed, 3);
        let b = 8;
        let mut query = vec![0f32; b * 2];
        uspc_core::rng::fill_uniform(&mut rng, -0.5, 0.5, &mut query);
        let policy: Vec<f32> = (0..b * 2).map(|i| if i % 2 == 0 { 1.0 } else { 3.0 }).collect(); // at the edge
        let mut out = Vec::new();
        sample_anchors(&mut rng, &spec, &query, &policy, &mut out).unwrap();
        let a = spec.per_query();
        prop_assert_eq!(out.len(), b * a * 2);
        for (j, x) in out.iter().enumerate() {
            prop_assert!(*x >= spec.low[j % 2] && *x <= spec.high[j % 2], "anchor {} out of bounds", x);
        }
        for i in 0..b {
            let q = [query[2 * i].clamp(-1.0, 1.0), query[2 * i + 1].clamp(0.0, 3.0)];
            prop_assert_eq!(&out[i * a * 2..i * a * 2 + 2], &q[..]);
        }
    }
}

#[test]
fn huge_lipschitz_gives_ucb_at_a_safe_query() {
    let (members, mut c) = members_and_case(5, 1, 32, 0.5);
    make_queries_safe(&mut c);
    let (p, t) = run_with(&c, &members, 1e7, 2.0);
    assert_query_ucb(&t, &c, &members, &p, 1e-5);
}

#[test]
fn zero_lipschitz_gives_min_ucb_over_safe_anchors() {
    let (members, c) = members_and_case(5, 2, 32, 0.5);
    let (p, t) = run_with(&c, &members, 0.0, 2.0);
    let mut checked = 0;
    for i in 0..c.b {
        let best = (0..c.a)
            .filter(|&j| safe(&c, i, j, p.h_q))
            .map(|j| {
                members
                    .stats(c.states[i], anchor(&c, i, j), p.beta, p.eps)
                    .2
            })
            .reduce(f32::min);
        if let Some(best) = best {
            assert!((t.y[i] - best).abs() < 1e-5, "{} vs {}", t.y[i], best);
            checked += 1;
        }
    }
    assert!(checked > 20, "most queries have a safe anchor");
}

#[test]
fn zero_beta_gives_the_ensemble_mean() {
    let (members, mut c) = members_and_case(6, 3, 32, 0.3);
    make_queries_safe(&mut c);
    let (p, t) = run_with(&c, &members, 1e7, 0.0);
    for i in 0..c.b {
        let (mean, std, _) = members.stats(c.states[i], anchor(&c, i, 0), 0.0, p.eps);
        assert!(std > 1e-3, "members disagree, so mean != UCB for beta > 0");
        assert!((t.y[i] - mean).abs() < 1e-5);
    }
}

#[test]
fn no_safe_anchor_falls_back_to_ucb_of_the_query() {
    let (members, mut c) = members_and_case(4, 4, 16, 0.0);
    c.s_target.iter_mut().for_each(|v| *v = 10.0);
    let (p, t) = run_with(&c, &members, 2.0, 2.0);
    assert_eq!(t.fallbacks, c.b);
    assert_eq!(t.safe_anchors, 0);
    assert_eq!((t.anchors, t.safe_share()), (c.b * c.a, 0.0));
    assert_eq!(t.evaluated_rows, c.b, "only the queries need the ensemble");
    assert_query_ucb(&t, &c, &members, &p, 1e-6);
}

#[test]
fn only_safe_anchors_are_evaluated() {
    let (members, c) = members_and_case(4, 5, 16, 0.5);
    let (_, t) = run_with(&c, &members, 2.0, 2.0);
    // The safe anchors (at h = 0.5) of every query from anchor `first` on.
    let safe_from = |first: usize| {
        (0..c.b)
            .flat_map(|i| (first..c.a).map(move |j| (i, j)))
            .filter(|&(i, j)| safe(&c, i, j, 0.5))
            .count()
    };
    let safe_non_query = safe_from(1);
    assert_eq!(t.evaluated_rows, c.b + safe_non_query);
    assert!(t.evaluated_rows < c.b * c.a);
    let safe_all = safe_from(0);
    assert_eq!(t.safe_anchors, safe_all);
    assert_eq!(t.safe_share(), safe_all as f64 / (c.b * c.a) as f64);
}

#[test]
fn single_member_std_is_the_floor() {
    let (mean, std, ucb) = ensemble_stats_host([3.0f32].into_iter(), 2.0, 0.01);
    assert_eq!((mean, std), (3.0, 0.01));
    assert!((ucb - 3.02).abs() < 1e-6);
    // Unbiased variance: values 1, 3 -> var 2.
    let (_, std, _) = ensemble_stats_host([1.0f32, 3.0].into_iter(), 0.0, 0.0);
    assert!((std - 2f32.sqrt()).abs() < 1e-6);
}

/// Anchors around a saturated policy (at a corner of the box, wide local noise), so many are
/// clamped onto the same corner; S_target random.
fn saturated_case(seed: u64, b: usize, k: usize, unsafe_frac: f32) -> Case {
    let mut rng = rng_for(seed, 2);
    let mut query = vec![0f32; b * D];
    uspc_core::rng::fill_uniform(&mut rng, -1.0, 1.0, &mut query);
    // Every other query sits on the policy's corner too, as a clamped exploration action does.
    for i in (0..b).step_by(2) {
        query[i * D..i * D + D].copy_from_slice(&[1.0, -1.0]);
    }
    let policy: Vec<f32> = (0..b).flat_map(|_| [1.0, -1.0]).collect();
    anchored(rng, &spec(k, 0.5), &query, &policy, unsafe_frac)
}

/// `run`, with the evaluator computing each corner twin once and copying it (what the
/// learner does); also checks that every copy is of an identical action of the same query.
fn run_deduped(c: &Case, members: &Members, p: &TargetParams) -> (SsnTargets, usize) {
    let m = members.c.len();
    let mut dups = 0;
    let t = targets(c.b, c.a, &c.anchors, &c.s_target, p, m, |rows, out| {
        let corners = Corners::of(rows, &c.anchors, c.a, &[-1.0; D], &[1.0; D]);
        let u = corners.unique.len();
        let mut computed = vec![0f32; m * u];
        for (r, &row) in corners.unique.iter().enumerate() {
            let row = row as usize;
            for mm in 0..m {
                computed[mm * u + r] =
                    members.value(mm, c.states[row / c.a], &c.anchors[row * D..row * D + D]);
            }
        }
        for (r, &src) in corners.source.iter().enumerate() {
            let (row, twin) = (rows[r] as usize, corners.unique[src as usize] as usize);
            assert_eq!(row / c.a, twin / c.a, "a copy crosses queries");
            assert_eq!(
                &c.anchors[row * D..row * D + D],
                &c.anchors[twin * D..twin * D + D],
                "a copy of a different action"
            );
        }
        corners.spread(&computed, out);
        dups = corners.duplicates();
        Ok(())
    })
    .unwrap();
    (t, dups)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// Computing each corner twin once changes no target, bit for bit, whatever the share of
    /// unsafe anchors and L; around a saturated policy it saves rows.
    #[test]
    fn corner_twins_computed_once_give_the_same_targets(
        seed in 0u64..10_000,
        unsafe_frac in 0.0f32..1.0,
        lipschitz in 0.0f32..3.0,
        saturated in proptest::bool::ANY,
    ) {
        let members = Members::new(4, 1.0, seed);
        let c = if saturated {
            saturated_case(seed, 16, 8, unsafe_frac)
        } else {
            case(seed, 16, 8, unsafe_frac)
        };
        let p = params(lipschitz, 2.0);
        let full = run(&c, &members, &p);
        let (deduped, dups) = run_deduped(&c, &members, &p);
        prop_assert_eq!(&full.y, &deduped.y);
        prop_assert_eq!(full.evaluated_rows, deduped.evaluated_rows);
        if saturated && unsafe_frac < 0.5 {
            prop_assert!(dups > 0, "a saturated policy's clamped anchors coincide");
        }
    }
}

/// Which anchors `Corners` merges, case by case (1-D box [-1, 1] unless named; 3 anchors per
/// query).
#[test]
fn corners_merge_only_identical_clamped_actions_of_one_query() {
    type Row = (&'static str, usize, Vec<f32>, Vec<u32>, Vec<u32>);
    // (name, act dim, anchors [2 queries x 3 anchors x d], expected unique, expected source)
    let cases: Vec<Row> = vec![
        (
            "1-D: both bounds, each once per query",
            1,
            vec![1.0, 1.0, -1.0, -1.0, 1.0, -1.0],
            vec![0, 2, 3, 4],
            vec![0, 0, 1, 2, 3, 2],
        ),
        (
            "interior actions are never merged, even when equal",
            1,
            vec![0.5, 0.5, 0.5, 0.2, 0.2, 1.0],
            vec![0, 1, 2, 3, 4, 5],
            vec![0, 1, 2, 3, 4, 5],
        ),
        (
            "2-D: the same corner merges, another corner or an edge does not",
            2,
            vec![
                1.0, -1.0, 1.0, -1.0, -1.0, -1.0, 1.0, 0.3, 1.0, 0.3, -1.0, 1.0,
            ],
            vec![0, 2, 3, 4, 5],
            vec![0, 0, 1, 2, 3, 4],
        ),
    ];
    for (name, d, anchors, unique, source) in cases {
        let rows: Vec<u32> = (0..6).collect();
        let c = Corners::of(&rows, &anchors, 3, &vec![-1.0; d], &vec![1.0; d]);
        assert_eq!(c.unique, unique, "case {name}: unique");
        assert_eq!(c.source, source, "case {name}: source");
        assert_eq!(c.duplicates(), 6 - unique.len(), "case {name}");
    }
}
