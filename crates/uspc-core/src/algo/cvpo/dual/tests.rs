use super::*;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Owned data of a synthetic problem.
#[derive(Debug, Clone)]
struct Data {
    q: Vec<f32>,
    c: Vec<Vec<f32>>,
    states: usize,
    samples: usize,
    eps: f64,
    h: Vec<f64>,
}

impl Data {
    fn problem(&self) -> DualProblem<'_> {
        DualProblem {
            q: &self.q,
            c: self.c.iter().map(|v| v.as_slice()).collect(),
            states: self.states,
            samples: self.samples,
            eps: self.eps,
            thresholds: self.h.clone(),
        }
    }
}

/// Q ~ N(0, 1); each cost is positively correlated with Q so that a large reward tilt
/// raises the expected cost (the constraint bites): c_i = 1 + 0.5 (rho_i q + noise).
fn synthetic(seed: u64, states: usize, samples: usize, nc: usize, eps: f64) -> Data {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n01 = Normal::new(0.0, 1.0).unwrap();
    let n = states * samples;
    let q: Vec<f32> = (0..n).map(|_| n01.sample(&mut rng) as f32).collect();
    let c = (0..nc)
        .map(|i| {
            let rho = 0.9 - 0.4 * i as f64;
            q.iter()
                .map(|&qv| {
                    let noise: f64 = n01.sample(&mut rng);
                    (1.0 + 0.5 * (rho * f64::from(qv) + 0.5 * noise)) as f32
                })
                .collect()
        })
        .collect();
    Data {
        q,
        c,
        states,
        samples,
        eps,
        h: vec![0.0; nc],
    }
}

/// Per-constraint mean over states of the weighted expected cost, and the mean KL of the
/// weights from uniform, at a point.
fn moments(p: &DualProblem, eta: f64, l: &[f64]) -> (Vec<f64>, f64) {
    let mut w = vec![0.0f32; p.q.len()];
    weights(p, eta, l, &mut w).unwrap();
    let k = p.samples;
    let mut ec = vec![0.0; p.c.len()];
    let mut kl = 0.0;
    for b in 0..p.states {
        for kk in 0..k {
            let wk = f64::from(w[b * k + kk]);
            for (i, ci) in p.c.iter().enumerate() {
                ec[i] += wk * f64::from(ci[b * k + kk]);
            }
            if wk > 0.0 {
                kl += wk * (wk * k as f64).ln();
            }
        }
    }
    let bf = p.states as f64;
    (ec.iter().map(|v| v / bf).collect(), kl / bf)
}

fn value(p: &DualProblem, eta: f64, l: &[f64]) -> f64 {
    dual_value(p, eta, l).unwrap()
}

#[test]
fn derivatives_match_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for (seed, nc) in [(1u64, 0usize), (2, 1), (3, 2), (4, 2)] {
        let mut d = synthetic(seed, 5, 12, nc, 0.1);
        d.h = (0..nc).map(|i| 0.8 + 0.1 * i as f64).collect();
        let p = d.problem();
        for _ in 0..4 {
            let eta: f64 = 10f64.powf(rng.random_range(-0.7..0.7));
            let l: Vec<f64> = (0..nc).map(|_| rng.random_range(0.0..3.0)).collect();
            let (v, g, h) = dual_grad_hess(&p, eta, &l).unwrap();
            assert!((v - value(&p, eta, &l)).abs() <= 1e-12 * (1.0 + v.abs()));
            let x: Vec<f64> = std::iter::once(eta).chain(l.iter().copied()).collect();
            let n = x.len();
            for j in 0..n {
                // Central differences with a step relative to the coordinate.
                let step = 1e-5 * (1.0 + x[j].abs());
                let mut xp = x.clone();
                let mut xm = x.clone();
                xp[j] += step;
                xm[j] -= step;
                let fd = (value(&p, xp[0], &xp[1..]) - value(&p, xm[0], &xm[1..])) / (2.0 * step);
                assert!(
                    (fd - g[j]).abs() <= 1e-5 * (1.0 + g[j].abs()),
                    "grad[{j}] {} vs fd {fd} at eta {eta} l {l:?}",
                    g[j]
                );
                let (_, gp, _) = dual_grad_hess(&p, xp[0], &xp[1..]).unwrap();
                let (_, gm, _) = dual_grad_hess(&p, xm[0], &xm[1..]).unwrap();
                for i in 0..n {
                    let fd = (gp[i] - gm[i]) / (2.0 * step);
                    assert!(
                        (fd - h[i][j]).abs() <= 1e-5 * (1.0 + h[i][j].abs()),
                        "hess[{i}][{j}] {} vs fd {fd} at eta {eta} l {l:?}",
                        h[i][j]
                    );
                }
            }
            // The Hessian is a covariance matrix (scaled by powers of 1/eta): symmetric with
            // a non-negative diagonal.
            for (i, row) in h.iter().enumerate() {
                assert!(row[i] >= 0.0);
                for (j, &v) in row.iter().enumerate() {
                    assert_eq!(v, h[j][i]);
                }
            }
        }
    }
}

#[test]
fn tiny_eta_is_stable() {
    let mut d = synthetic(11, 3, 8, 1, 0.1);
    d.h = vec![1.0];
    let p = d.problem();
    let (v, g, h) = dual_grad_hess(&p, 1e-6, &[0.5]).unwrap();
    assert!(v.is_finite() && g.iter().all(|x| x.is_finite()));
    assert!(h.iter().flatten().all(|x| x.is_finite()));
    // At eta -> 0 the dual tends to eta*eps + lambda*h + mean_b max_k z_bk.
    let mut max_mean = 0.0;
    for b in 0..3 {
        let m = (0..8)
            .map(|k| f64::from(d.q[b * 8 + k]) - 0.5 * f64::from(d.c[0][b * 8 + k]))
            .fold(f64::NEG_INFINITY, f64::max);
        max_mean += m / 3.0;
    }
    let lim = 1e-6 * 0.1 + 0.5 + max_mean - 1e-6 * (8f64).ln();
    assert!((v - lim).abs() < 1e-9, "{v} vs {lim}");
    let mut w = vec![0.0f32; 24];
    weights(&p, 1e-6, &[0.5], &mut w).unwrap();
    for b in 0..3 {
        let row = &w[b * 8..(b + 1) * 8];
        assert!(row.iter().all(|v| v.is_finite()));
        assert!((row.iter().map(|&v| f64::from(v)).sum::<f64>() - 1.0).abs() < 1e-6);
    }
}

/// Log-spaced grid of `n` points on `[a, b]`.
fn log_grid(a: f64, b: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| (a.ln() + (b.ln() - a.ln()) * i as f64 / (n - 1) as f64).exp())
        .collect()
}

fn lin_grid(a: f64, b: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| a + (b - a) * i as f64 / (n - 1) as f64)
        .collect()
}

/// Best point over the product of an eta grid and per-constraint lambda grids.
fn grid_min(p: &DualProblem, etas: &[f64], lgrids: &[Vec<f64>]) -> (f64, f64, Vec<f64>) {
    let nc = lgrids.len();
    let mut best = (f64::INFINITY, 0.0, vec![0.0; nc]);
    let mut idx = vec![0usize; nc];
    loop {
        let l: Vec<f64> = (0..nc).map(|i| lgrids[i][idx[i]]).collect();
        for &eta in etas {
            let v = value(p, eta, &l);
            if v < best.0 {
                best = (v, eta, l.clone());
            }
        }
        // Odometer over the lambda grids.
        let mut i = 0;
        loop {
            if i == nc {
                return best;
            }
            idx[i] += 1;
            if idx[i] < lgrids[i].len() {
                break;
            }
            idx[i] = 0;
            i += 1;
        }
    }
}

/// Coarse grid (eta log 1e-3..1e3, lambda on [0, 20]) then a finer grid around its best.
/// Returns the refined best and the refined grid's resolution (eta ratio, lambda step).
fn brute_force(
    p: &DualProblem,
    n_eta: usize,
    n_l: usize,
    n_fine: usize,
) -> ((f64, f64, Vec<f64>), f64, f64) {
    let nc = p.constraints();
    let etas = log_grid(1e-3, 1e3, n_eta);
    let ratio = (1e6f64).ln() / (n_eta - 1) as f64;
    let lstep = 20.0 / (n_l - 1) as f64;
    let coarse = grid_min(p, &etas, &vec![lin_grid(0.0, 20.0, n_l); nc]);
    let (_, e0, l0) = &coarse;
    let fine_etas = log_grid(e0 * (-ratio).exp(), e0 * ratio.exp(), n_fine);
    let fine_l: Vec<Vec<f64>> = l0
        .iter()
        .map(|&l| lin_grid((l - lstep).max(0.0), l + lstep, n_fine))
        .collect();
    let fine = grid_min(p, &fine_etas, &fine_l);
    let fine_ratio = (2.0 * ratio / (n_fine - 1) as f64).exp();
    let fine_lstep = 2.0 * lstep / (n_fine - 1) as f64;
    (fine, fine_ratio, fine_lstep)
}

/// Checks a solution against a brute-force minimum: the solver is never worse than the
/// grid, at most 1e-4 relative better, and its parameters lie within `cells` refined grid
/// steps of the grid's argmin.
fn check_against_grid(
    p: &DualProblem,
    sol: &DualSolution,
    grid: &(f64, f64, Vec<f64>),
    ratio: f64,
    lstep: f64,
    cells: f64,
) {
    let (gv, ge, gl) = grid;
    assert!(sol.converged, "{sol:?}");
    assert!(
        sol.value <= gv + 1e-12 * (1.0 + gv.abs()),
        "{sol:?} vs grid {grid:?}"
    );
    assert!(
        gv - sol.value <= 1e-4 * (1.0 + sol.value.abs()),
        "{sol:?} vs grid {grid:?}"
    );
    let eta_cells = (sol.eta / ge).ln().abs() / ratio.ln();
    assert!(
        eta_cells <= cells,
        "eta {} vs grid {ge}: {eta_cells} cells",
        sol.eta
    );
    for (l, g) in sol.lambdas.iter().zip(gl) {
        assert!((l - g).abs() <= cells * lstep, "lambda {l} vs grid {g}");
    }
    assert!((value(p, sol.eta, &sol.lambdas) - sol.value).abs() < 1e-12);
}

fn assert_kkt(p: &DualProblem, sol: &DualSolution, s: &DualSettings) {
    let (v, g, _) = dual_grad_hess(p, sol.eta, &sol.lambdas).unwrap();
    assert!(sol.grad_norm <= s.tol * (1.0 + v.abs()));
    let (ec, kl) = moments(p, sol.eta, &sol.lambdas);
    for (i, &l) in sol.lambdas.iter().enumerate() {
        // dg/dlambda_i = h_i - E_w[c_i]: complementary slackness.
        assert!((g[1 + i] - (p.thresholds[i] - ec[i])).abs() < 1e-6);
        assert!(
            (l * (p.thresholds[i] - ec[i])).abs() < 1e-5,
            "lambda {l} slack {}",
            p.thresholds[i] - ec[i]
        );
        assert!(ec[i] <= p.thresholds[i] + 1e-5, "constraint {i} violated");
    }
    if sol.eta > s.eta_min {
        // Interior eta: the KL bound is tight.
        assert!((kl - p.eps).abs() < 1e-5, "kl {kl} vs eps {}", p.eps);
    }
}

/// `sol` against a brute-force grid of `(n_eta, n_l, n_fine)` points, within one refined cell,
/// and against the KKT conditions; returns the grid's best point.
fn assert_matches_grid(
    p: &DualProblem,
    sol: &DualSolution,
    s: &DualSettings,
    (n_eta, n_l, n_fine): (usize, usize, usize),
) -> (f64, f64, Vec<f64>) {
    let (grid, ratio, lstep) = brute_force(p, n_eta, n_l, n_fine);
    check_against_grid(p, sol, &grid, ratio, lstep, 1.0);
    assert_kkt(p, sol, s);
    grid
}

/// The solution with every threshold out of reach (1e3), and the per-constraint expected
/// costs under its weights (the unconstrained tilted means).
fn unconstrained(d: &mut Data, s: &DualSettings) -> (DualSolution, Vec<f64>) {
    let nc = d.c.len();
    d.h = vec![1e3; nc];
    let free = solve(&d.problem(), None, s).unwrap();
    let (ec, _) = moments(&d.problem(), free.eta, &vec![0.0; nc]);
    (free, ec)
}

/// Sets the thresholds to `h` and solves from a cold start, printing the solution as `what`.
fn solve_at(d: &mut Data, h: Vec<f64>, s: &DualSettings, what: &str) -> DualSolution {
    d.h = h;
    let sol = solve(&d.problem(), None, s).unwrap();
    println!("{what}: {sol:?}, h {:?}", d.h);
    sol
}

/// Per-constraint mean cost under uniform weights, and under the unconstrained solution's
/// (see `unconstrained`): thresholds between the two are reachable but binding.
fn reference_costs(d: &mut Data, s: &DualSettings) -> (Vec<f64>, Vec<f64>) {
    let n = (d.states * d.samples) as f64;
    let uniform =
        d.c.iter()
            .map(|c| c.iter().map(|&v| f64::from(v)).sum::<f64>() / n)
            .collect();
    (uniform, unconstrained(d, s).1)
}

#[test]
fn no_active_constraint_matches_grid() {
    let mut d = synthetic(21, 6, 16, 1, 0.1);
    let s = DualSettings::default();
    // Find the tilted expected cost at the unconstrained optimum and set h above it.
    let (free, ec) = unconstrained(&mut d, &s);
    assert_eq!(free.lambdas, vec![0.0]);
    let sol = solve_at(&mut d, vec![ec[0] + 0.05], &s, "no active constraint");
    let p = d.problem();
    assert_eq!(sol.lambdas, vec![0.0]);
    // Same optimum as without the constraint, up to the gradient tolerance.
    assert!((sol.eta - free.eta).abs() < 1e-4 * free.eta);
    let grid = assert_matches_grid(&p, &sol, &s, (400, 201, 81));
    assert_eq!(grid.2, vec![0.0]);
}

#[test]
fn one_active_constraint_matches_grid() {
    let mut d = synthetic(22, 6, 16, 1, 0.1);
    let s = DualSettings::default();
    let (uniform, ec_free) = reference_costs(&mut d, &s);
    // Between the uniform mean and the unconstrained tilted mean: reachable, but binding.
    let h = vec![0.5 * (uniform[0] + ec_free[0])];
    let sol = solve_at(&mut d, h, &s, "one active constraint");
    let p = d.problem();
    assert!(sol.lambdas[0] > 0.1 && sol.lambdas[0] < 19.0, "{sol:?}");
    let (ec, _) = moments(&p, sol.eta, &sol.lambdas);
    assert!(
        (ec[0] - d.h[0]).abs() < 1e-3,
        "E_w[c] {} vs h {}",
        ec[0],
        d.h[0]
    );
    assert_matches_grid(&p, &sol, &s, (400, 201, 81));
}

#[test]
fn two_constraints_match_grid() {
    let mut d = synthetic(23, 4, 12, 2, 0.2);
    let s = DualSettings::default();
    let (uniform, ec_free) = reference_costs(&mut d, &s);
    // The first binds, the second is left slack.
    let h = vec![0.5 * (uniform[0] + ec_free[0]), ec_free[1] + 0.5];
    let sol = solve_at(&mut d, h, &s, "two constraints");
    let p = d.problem();
    assert!(sol.lambdas[0] > 0.1, "{sol:?}");
    assert_eq!(sol.lambdas[1], 0.0);
    assert_matches_grid(&p, &sol, &s, (120, 41, 21));

    // Both binding.
    let h = (0..2)
        .map(|i| 0.6 * uniform[i] + 0.4 * ec_free[i])
        .collect();
    let sol = solve_at(&mut d, h, &s, "two constraints, both tight candidates");
    let p = d.problem();
    assert!(sol.lambdas.iter().any(|&l| l > 0.1), "{sol:?}");
    assert_matches_grid(&p, &sol, &s, (120, 41, 21));
}

#[test]
fn weights_are_distributions() {
    let mut d = synthetic(31, 5, 10, 2, 0.1);
    d.h = vec![1.0, 1.0];
    let p = d.problem();
    let mut w = vec![0.0f32; 50];
    for (eta, l) in [(0.01, [0.0, 0.0]), (0.5, [1.0, 2.0]), (3.0, [0.3, 0.0])] {
        weights(&p, eta, &l, &mut w).unwrap();
        for b in 0..5 {
            let row = &w[b * 10..(b + 1) * 10];
            assert!(row.iter().all(|&v| v >= 0.0));
            let sum: f64 = row.iter().map(|&v| f64::from(v)).sum();
            assert!((sum - 1.0).abs() < 1e-6, "sum {sum}");
        }
    }
    // Low temperature puts (almost) all mass on the best action.
    weights(&p, 1e-4, &[0.0, 0.0], &mut w).unwrap();
    for b in 0..5 {
        let row = &d.q[b * 10..(b + 1) * 10];
        let best = (0..10).max_by(|&i, &j| row[i].total_cmp(&row[j])).unwrap();
        assert!(w[b * 10 + best] > 0.999);
    }
    // High temperature without multipliers: uniform.
    weights(&p, 1e6, &[0.0, 0.0], &mut w).unwrap();
    assert!(w.iter().all(|&v| (v - 0.1).abs() < 1e-5));
    assert!(matches!(
        weights(&p, 1.0, &[0.0, 0.0], &mut [0.0f32; 49]),
        Err(Error::Input(_))
    ));
}

#[test]
fn warm_start_and_iteration_counts() {
    let s = DualSettings::default();
    let mut counts = Vec::new();
    let mut nearby = Vec::new();
    for seed in 0..20u64 {
        let nc = 1 + (seed % 2) as usize;
        let mut d = synthetic(100 + seed, 32, 16, nc, 0.1);
        d.h = vec![1.0; nc];
        let p = d.problem();
        let cold = solve(&p, None, &s).unwrap();
        assert!(cold.converged, "{cold:?}");
        assert!(cold.iterations <= 20, "{cold:?}");
        counts.push(cold.iterations);
        let warm = solve(&p, Some((cold.eta, &cold.lambdas)), &s).unwrap();
        assert!(warm.converged && warm.iterations <= 2, "{warm:?}");
        assert!((warm.value - cold.value).abs() <= 1e-9 * (1.0 + cold.value.abs()));
        // A nearby problem (the next learner step) from the previous solution.
        let mut d2 = synthetic(100 + seed, 32, 16, nc, 0.1);
        for v in d2.q.iter_mut() {
            *v *= 1.05;
        }
        d2.h = vec![1.0; nc];
        let next = solve(&d2.problem(), Some((cold.eta, &cold.lambdas)), &s).unwrap();
        assert!(next.converged && next.iterations <= 8, "{next:?}");
        nearby.push(next.iterations);
    }
    counts.sort_unstable();
    nearby.sort_unstable();
    println!("cold-start iterations (sorted): {counts:?}");
    println!("warm start on a 5%-rescaled problem (sorted): {nearby:?}");
    // Larger reward scale: eta* far from the start of 1.
    for scale in [0.01f32, 100.0] {
        let mut d = synthetic(5, 16, 32, 1, 0.1);
        for v in d.q.iter_mut().chain(d.c[0].iter_mut()) {
            *v *= scale;
        }
        d.h = vec![f64::from(scale)];
        let sol = solve(&d.problem(), None, &s).unwrap();
        println!("reward scale {scale}: {sol:?}");
        assert!(sol.converged && sol.iterations <= 30, "{sol:?}");
    }
}

/// A problem with one constraint, of threshold `h`, and `eps = 0.1`.
fn one_constraint<'a>(
    q: &'a [f32],
    c: &'a [f32],
    states: usize,
    samples: usize,
    h: f64,
) -> DualProblem<'a> {
    DualProblem {
        q,
        c: vec![c],
        states,
        samples,
        eps: 0.1,
        thresholds: vec![h],
    }
}

#[test]
fn degenerate_problems_stop_at_bounds() {
    let s = DualSettings::default();
    // All actions equal: no tilt is worth its KL, eta goes to its lower bound.
    let q = vec![1.0f32; 8];
    let c = vec![0.5f32; 8];
    let p = one_constraint(&q, &c, 2, 4, 1.0);
    let sol = solve(&p, None, &s).unwrap();
    assert!(sol.converged, "{sol:?}");
    assert_eq!(sol.eta, s.eta_min);
    assert_eq!(sol.lambdas, vec![0.0]);
    // Infeasible threshold (below every cost): lambda runs to its cap.
    let p = DualProblem {
        thresholds: vec![0.1],
        ..p
    };
    let sol = solve(&p, None, &s).unwrap();
    assert!(sol.converged, "{sol:?}");
    assert_eq!(sol.lambdas, vec![s.lambda_max]);
    // One sample per state: the KL is always 0.
    let p = DualProblem {
        c: vec![],
        states: 8,
        samples: 1,
        thresholds: vec![],
        ..p
    };
    let sol = solve(&p, None, &s).unwrap();
    assert!(sol.converged && sol.eta == s.eta_min, "{sol:?}");
}

#[test]
fn bad_inputs_are_rejected() {
    let q = vec![0.0f32, 1.0, 2.0, 3.0];
    let c = vec![0.0f32, 1.0, 0.0, 1.0];
    let ok = one_constraint(&q, &c, 2, 2, 0.5);
    assert!(ok.validate().is_ok());
    let s = DualSettings::default();
    let nan_q = vec![0.0f32, f32::NAN, 2.0, 3.0];
    let inf_c = vec![0.0f32, 1.0, f32::INFINITY, 1.0];
    let short = vec![0.0f32; 3];
    let bad: Vec<DualProblem> = vec![
        DualProblem {
            q: &nan_q,
            ..ok.clone()
        },
        DualProblem {
            c: vec![&inf_c],
            ..ok.clone()
        },
        DualProblem {
            q: &short,
            ..ok.clone()
        },
        DualProblem {
            c: vec![&short],
            ..ok.clone()
        },
        DualProblem {
            states: 0,
            ..ok.clone()
        },
        DualProblem {
            samples: 0,
            ..ok.clone()
        },
        DualProblem {
            states: 1,
            ..ok.clone()
        },
        DualProblem {
            eps: 0.0,
            ..ok.clone()
        },
        DualProblem {
            eps: -0.1,
            ..ok.clone()
        },
        DualProblem {
            eps: f64::NAN,
            ..ok.clone()
        },
        DualProblem {
            thresholds: vec![],
            ..ok.clone()
        },
        DualProblem {
            thresholds: vec![f64::NAN],
            ..ok.clone()
        },
        DualProblem {
            c: vec![&c, &c],
            ..ok.clone()
        },
    ];
    for p in &bad {
        assert!(matches!(solve(p, None, &s), Err(Error::Input(_))), "{p:?}");
        assert!(matches!(dual_value(p, 1.0, &[0.0]), Err(Error::Input(_))));
        assert!(matches!(
            dual_grad_hess(p, 1.0, &[0.0]),
            Err(Error::Input(_))
        ));
        let mut w = vec![0.0f32; 4];
        assert!(matches!(
            weights(p, 1.0, &[0.0], &mut w),
            Err(Error::Input(_))
        ));
    }
    // Bad points and warm starts.
    for (eta, l) in [(0.0, vec![0.0]), (-1.0, vec![0.0]), (f64::NAN, vec![0.0])] {
        assert!(matches!(dual_value(&ok, eta, &l), Err(Error::Input(_))));
    }
    assert!(matches!(dual_value(&ok, 1.0, &[]), Err(Error::Input(_))));
    assert!(matches!(
        dual_value(&ok, 1.0, &[f64::NAN]),
        Err(Error::Input(_))
    ));
    assert!(matches!(
        solve(&ok, Some((1.0, &[0.0, 0.0])), &s),
        Err(Error::Input(_))
    ));
    assert!(matches!(
        solve(&ok, Some((f64::NAN, &[0.0])), &s),
        Err(Error::Input(_))
    ));
    // Out-of-box warm starts are clamped, not rejected.
    assert!(solve(&ok, Some((-5.0, &[-1.0])), &s).unwrap().converged);
    // Bad settings are config errors.
    for bad in [
        DualSettings {
            eta_min: 0.0,
            ..s.clone()
        },
        DualSettings {
            eta_min: 2.0,
            eta_max: 1.0,
            ..s.clone()
        },
        DualSettings {
            lambda_max: -1.0,
            ..s.clone()
        },
        DualSettings {
            tol: f64::NAN,
            ..s.clone()
        },
    ] {
        assert!(matches!(solve(&ok, None, &bad), Err(Error::Config(_))));
    }
}

/// A random small problem: B 1..8, K 2..32, C 1..2, thresholds anywhere from below the
/// cheapest to above the dearest action (so infeasible and slack cases both occur).
fn small_problem() -> impl Strategy<Value = Data> {
    (
        1usize..8,
        2usize..32,
        1usize..=2,
        any::<u64>(),
        0.01f64..1.0,
    )
        .prop_map(|(states, samples, nc, seed, eps)| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let n = states * samples;
            let qs: f64 = 10f64.powf(rng.random_range(-1.0..1.0));
            let q = (0..n)
                .map(|_| (qs * rng.random_range(-1.0..1.0)) as f32)
                .collect();
            let c: Vec<Vec<f32>> = (0..nc)
                .map(|_| (0..n).map(|_| rng.random_range(0.0f32..2.0)).collect())
                .collect();
            let h = (0..nc).map(|_| rng.random_range(0.0..2.0)).collect();
            Data {
                q,
                c,
                states,
                samples,
                eps,
                h,
            }
        })
}

/// Weak duality: if some target meets every constraint, g >= its E[q] >= mean_b min_k q,
/// so a dual value below this proves the problem infeasible.
fn feasible_floor(d: &Data) -> f64 {
    let per_state =
        d.q.chunks(d.samples)
            .map(|qs| qs.iter().copied().fold(f32::INFINITY, f32::min) as f64);
    per_state.sum::<f64>() / d.states as f64
}

/// Problems CI's random cases found (2026-12-17): two constraints each satisfiable alone
/// but not together, and a KL bound too loose to bind, so eta sits at its floor and the
/// dual is piecewise linear to f64. Newton zigzagged across the kink and used every
/// iteration; the ridge step (tried only where Newton sees no curvature) goes along it,
/// and both now converge, towards the box, proving themselves infeasible.
#[test]
fn jointly_infeasible_constraints_at_the_eta_floor_converge_towards_the_box() {
    // (name, converges, q, costs, eps, thresholds), each of two states of two samples.
    #[rustfmt::skip]
    let cases = [
        ("two states, two samples", true,
            [0.05218824, 0.087769896, -0.0705874, 0.09358852],
            [[1.1560597, 0.44848657, 0.91425586, 0.77403474],
                [1.0691049, 1.9488759, 1.7559018, 1.633493]],
            0.9708695303830512, [0.6273307536418189, 1.5672148250138282]),
        ("larger q spread", true,
            [3.205756, -0.60533553, -3.3396904, -4.739571],
            [[0.69405985, 0.37724853, 0.54988813, 1.1818912],
                [0.79952574, 1.8165269, 1.7079334, 1.5915055]],
            0.5550002910196329, [0.7496825084477146, 1.2197323496934556]),
    ];
    let s = DualSettings::default();
    for (name, converges, q, c, eps, h) in cases {
        let d = Data {
            q: q.to_vec(),
            c: c.iter().map(|costs| costs.to_vec()).collect(),
            states: 2,
            samples: 2,
            eps,
            h: h.to_vec(),
        };
        let sol = solve(&d.problem(), None, &s).unwrap();
        assert_eq!(sol.converged, converges, "{name}: {sol:?}");
        assert!(sol.value < feasible_floor(&d), "{name}: {sol:?}");
        assert!(
            sol.lambdas.iter().any(|&l| l > 0.1 * s.lambda_max),
            "{name}: {sol:?}"
        );
    }
}

proptest! {
    #[test]
    fn solve_beats_random_feasible_points(d in small_problem(), seed in any::<u64>()) {
        let p = d.problem();
        let s = DualSettings::default();
        let sol = solve(&p, None, &s).unwrap();
        // A jointly infeasible problem has no minimum: lambda heads for the box, where
        // the crawl may use every iteration. The value then proves the infeasibility.
        if !(sol.converged && sol.iterations < s.max_iters) {
            prop_assert!(sol.value < feasible_floor(&d), "{:?}", sol);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let slack = 1e-9 * (1.0 + sol.value.abs());
        for _ in 0..200 {
            let eta = 10f64.powf(rng.random_range(-3.0..3.0));
            let l: Vec<f64> = (0..p.constraints())
                .map(|_| 10f64.powf(rng.random_range(-3.0..2.0)) - 1e-3)
                .collect();
            let v = value(&p, eta, &l);
            prop_assert!(sol.value <= v + slack, "{:?} vs {} at {} {:?}", sol, v, eta, l);
        }
    }
}
