use super::*;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

type Mat = Vec<Vec<f64>>;

fn mat_vec(h: &[Vec<f64>], v: &[f64]) -> Vec<f64> {
    h.iter().map(|row| dot(row, v)).collect()
}

/// `v -> H v` for a dense `H`, as the caller's closure would give it.
fn fvp_of(h: &Mat) -> impl FnMut(&[f64]) -> Result<Vec<f64>> + '_ {
    move |v: &[f64]| Ok(mat_vec(h, v))
}

fn diag(d: &[f64]) -> Mat {
    (0..d.len())
        .map(|i| {
            (0..d.len())
                .map(|j| if i == j { d[i] } else { 0.0 })
                .collect()
        })
        .collect()
}

/// `M Mᵀ / n + floor I` for `M` with entries in [-1, 1].
fn random_spd(rng: &mut ChaCha8Rng, n: usize, floor: f64) -> Mat {
    let m: Mat = (0..n)
        .map(|_| (0..n).map(|_| rng.random_range(-1.0..1.0)).collect())
        .collect();
    (0..n)
        .map(|i| {
            (0..n)
                .map(|j| dot(&m[i], &m[j]) / n as f64 + if i == j { floor } else { 0.0 })
                .collect()
        })
        .collect()
}

/// Lower-triangular `L` with `H = L Lᵀ`.
fn cholesky(h: &Mat) -> Mat {
    let n = h.len();
    let mut l = vec![vec![0.0; n]; n];
    for i in 0..n {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i][k] * l[j][k]).sum();
            l[i][j] = if i == j {
                (h[i][i] - s).sqrt()
            } else {
                (h[i][j] - s) / l[j][j]
            };
        }
    }
    l
}

/// `x = L⁻ᵀ u`, so that `xᵀHx = |u|²`.
fn from_whitened(l: &Mat, u: &[f64]) -> Vec<f64> {
    let n = u.len();
    let mut x = vec![0.0; n];
    for i in (0..n).rev() {
        let s: f64 = (i + 1..n).map(|k| l[k][i] * x[k]).sum();
        x[i] = (u[i] - s) / l[i][i];
    }
    x
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// CG with `product` as the Hessian-vector product, and how many products it took.
fn cg_counting(
    mut product: impl FnMut(&[f64]) -> Vec<f64>,
    b: &[f64],
    iters: usize,
    tol: f64,
) -> (Vec<f64>, usize) {
    let mut calls = 0;
    let x = conjugate_gradient(
        |v: &[f64]| {
            calls += 1;
            Ok(product(v))
        },
        b,
        iters,
        tol,
    )
    .unwrap();
    (x, calls)
}

fn cfg_with_kl(target_kl: f64) -> CpoConfig {
    CpoConfig {
        target_kl,
        ..CpoConfig::default()
    }
}

// ---------------------------------------------------------------- conjugate gradient

#[test]
fn cg_solves_random_spd_systems() {
    // Right-hand sides of norm 1000: OmniSafe's 1e-6 in `pᵀHp + 1e-6` stalls CG once
    // `|residual|` is ~1e-3, which is then ~1e-6 relative (`cg_eps_limits_small_systems`).
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for n in [1, 2, 5, 10] {
        for _ in 0..20 {
            let h = random_spd(&mut rng, n, 0.5);
            let b: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b = scaled(&b, 1000.0 / dot(&b, &b).sqrt());
            let (x, calls) = cg_counting(|v| mat_vec(&h, v), &b, 15, 1e-10);
            let res: Vec<f64> = mat_vec(&h, &x).iter().zip(&b).map(|(a, c)| a - c).collect();
            let rel = dot(&res, &res).sqrt() / dot(&b, &b).sqrt();
            assert!(rel < 1e-6, "n = {n}: relative residual {rel}");
            assert!(calls <= 15, "n = {n}: {calls} products");
        }
    }
}

#[test]
fn cg_eps_limits_small_systems() {
    // OmniSafe's alpha = rᵀr / (pᵀHp + 1e-6): for H = I and b = (1e-4, 0) the first step is
    // x = b 1e-8 / (1e-8 + 1e-6) = b / 101, far from H⁻¹b = b.
    let x = conjugate_gradient(|v: &[f64]| Ok(v.to_vec()), &[1e-4, 0.0], 1, 1e-10).unwrap();
    assert!((x[0] - 1e-4 / 101.0).abs() < 1e-18 && x[1] == 0.0, "{x:?}");
}

#[test]
fn cg_stops_early_and_within_iters() {
    // H = 2I: one step solves it exactly (up to the 1e-6 in the denominator), then the
    // residual |b| 1e-6 / (|b|² 2 + 1e-6) is not below 1e-10, so it goes on; with tol 1e-3 it
    // stops after the first product.
    let h = diag(&[2.0, 2.0, 2.0]);
    let b = [1.0, -2.0, 3.0];
    let (x, calls) = cg_counting(|v| mat_vec(&h, v), &b, 15, 1e-3);
    assert_eq!(calls, 1);
    assert!(max_abs_diff(&x, &[0.5, -1.0, 1.5]) < 1e-6, "{x:?}");

    // An ill-conditioned 8-d system is cut off at exactly `iters` products.
    let h = diag(&[1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0]);
    let (_, calls) = cg_counting(|v| mat_vec(&h, v), &[1.0; 8], 3, 1e-10);
    assert_eq!(calls, 3);

    // b = 0: x = 0 after one (zero) product, as OmniSafe.
    let (x, calls) = cg_counting(|v| v.to_vec(), &[0.0, 0.0], 15, 1e-10);
    assert_eq!((x, calls), (vec![0.0, 0.0], 1));
}

#[test]
fn cg_refuses_bad_products_and_inputs() {
    let short = |_: &[f64]| Ok(vec![1.0]);
    assert!(matches!(
        conjugate_gradient(short, &[1.0, 2.0], 5, 1e-10),
        Err(Error::Input(_))
    ));
    let failing = |_: &[f64]| Err(Error::Input("boom".into()));
    assert!(conjugate_gradient(failing, &[1.0], 5, 1e-10).is_err());
    let id = |v: &[f64]| Ok(v.to_vec());
    assert!(matches!(
        conjugate_gradient(id, &[f64::NAN], 5, 1e-10),
        Err(Error::Input(_))
    ));
}

// ---------------------------------------------------------------- the five cases by hand

/// One hand-solved subproblem: `max g·x  s.t.  b·x + c <= 0,  ½ xᵀHx <= δ = 0.5`, so the trust
/// region is `xᵀHx <= 1`.
struct HandCase {
    name: &'static str,
    h: [f64; 2],
    g: [f64; 2],
    b: [f64; 2],
    c: f64,
    case: OptimCase,
    step: [f64; 2],
    lambda: f64,
    nu: f64,
}

/// `(name, diagonal of H, g, b, c, case, step, lambda, nu)`.
type HandRow = (
    &'static str,
    [f64; 2],
    [f64; 2],
    [f64; 2],
    f64,
    OptimCase,
    [f64; 2],
    f64,
    f64,
);

fn hand_cases() -> Vec<HandCase> {
    use OptimCase::*;
    let r3 = 3f64.sqrt();
    let h = 0.5f64.sqrt();
    let s = 0.75f64.sqrt();
    // The multipliers of the cases with both constraints active.
    let (lambda, nu_in, nu_out) = (2.0 / r3, 1.0 - 1.0 / r3, 1.0 + 1.0 / r3);
    #[rustfmt::skip]
    let rows: Vec<HandRow> = vec![
        // b·b = 1e-8 <= 1e-6 and c < 0: TRPO, x = g / |g| = (0.6, 0.8); alpha = 1/5,
        // lambda = 1/alpha = 5.
        ("4: no cost gradient",
            [1.0, 1.0], [3.0, 4.0], [1e-4, 0.0], -1.0, NoCostGradient, [0.6, 0.8], 5.0, 0.0),
        // s = 1, B = 1 - 4 < 0: the plane x2 = 2 misses the unit disk. x = (1, 0), lambda = 1.
        ("3: whole trust region feasible",
            [1.0, 1.0], [1.0, 0.0], [0.0, 1.0], -2.0, AllFeasible, [1.0, 0.0], 1.0, 0.0),
        // H = diag(4, 1): H⁻¹g = (0.5, 0), q = 1, alpha = 1, x = (0.5, 0) on 4x1² + x2² = 1;
        // s = 1, B = 1 - 25 < 0.
        ("3: whole trust region feasible, diagonal H",
            [4.0, 1.0], [2.0, 0.0], [0.0, 1.0], -5.0, AllFeasible, [0.5, 0.0], 1.0, 0.0),
        // s = 1.25, B = 1 - 0.81/1.25 = 0.352 >= 0: the plane 0.5 x1 + x2 = 0.9 cuts the disk,
        // but TRPO's (1, 0) has b·x + c = -0.4 < 0: constraint inactive, nu = 0,
        // lambda = sqrt(q / 2δ) = 1.
        ("2: boundary crosses, constraint inactive",
            [1.0, 1.0], [1.0, 0.0], [0.5, 1.0], -0.9, PartlyFeasible, [1.0, 0.0], 1.0, 0.0),
        // max x1 + x2 s.t. x1 <= 0.5, |x|² <= 1. TRPO's (1, 1)/√2 violates x1 <= 0.5, so both
        // are active: x = (0.5, √0.75). KKT: g - nu b = lambda H x (H = I), so
        // x2 = 1/lambda = √3/2 -> lambda = 2/√3; x1 = (1 - nu)/lambda = 0.5 -> nu = 1 - 1/√3.
        ("2: both constraints active",
            [1.0, 1.0], [1.0, 1.0], [1.0, 0.0], -0.5, PartlyFeasible, [0.5, s], lambda, nu_in),
        // H = diag(4, 1): with u = 2 x1, v = x2 this is the case above (g = (1, 1), b = (1, 0)
        // in (u, v)): u = 0.5, v = √0.75, so x = (0.25, √0.75); the multipliers are the same:
        // H x = (1, √0.75) = ((2 - 2nu), 1)/lambda.
        ("2: both constraints active, diagonal H",
            [4.0, 1.0], [2.0, 1.0], [2.0, 0.0], -0.5, PartlyFeasible, [0.25, s], lambda, nu_in),
        // c = 0.5 > 0, B = 0.75 >= 0: max x1 + x2 s.t. x1 <= -0.5, |x|² <= 1. On the arc
        // x = (cos t, sin t), t in [120°, 240°], x1 + x2 peaks at t = 120°: x = (-0.5, √0.75).
        // KKT: x2 = 1/lambda -> lambda = 2/√3; x1 = (1 - nu)/lambda = -0.5 -> nu = 1 + 1/√3.
        ("1: recovery, both constraints active",
            [1.0, 1.0], [1.0, 1.0], [1.0, 0.0], 0.5, FeasibleRecovery, [-0.5, s], lambda, nu_out),
        // c = 0.5 > 0 but TRPO's (-1, 1)/√2 already has x1 <= -0.5: constraint inactive,
        // nu = 0, lambda = sqrt(q / 2δ) = √2.
        ("1: recovery, TRPO step feasible",
            [1.0, 1.0], [-1.0, 1.0], [1.0, 0.0], 0.5, FeasibleRecovery, [-h, h], 2f64.sqrt(), 0.0),
        // c = 2, s = 1, B = 1 - 4 < 0: x2 <= -2 misses the disk. Recovery minimises b·x over the
        // region: x = -sqrt(2δ/s) H⁻¹b = (0, -1), nu = 1, lambda = 0.
        ("0: infeasible recovery",
            [1.0, 1.0], [1.0, 0.0], [0.0, 1.0], 2.0, InfeasibleRecovery, [0.0, -1.0], 0.0, 1.0),
        // H = diag(4, 1): p = H⁻¹b = (0.5, 0), s = 1, B = 1 - 25 < 0; x = -p = (-0.5, 0).
        ("0: infeasible recovery, diagonal H",
            [4.0, 1.0], [0.0, 1.0], [2.0, 0.0], 5.0, InfeasibleRecovery, [-0.5, 0.0], 0.0, 1.0),
    ];
    rows.into_iter()
        .map(|(name, h, g, b, c, case, step, lambda, nu)| HandCase {
            name,
            h,
            g,
            b,
            c,
            case,
            step,
            lambda,
            nu,
        })
        .collect()
}

#[test]
fn every_case_matches_its_hand_solution() {
    let cfg = cfg_with_kl(0.5);
    for t in hand_cases() {
        let h = diag(&t.h);
        let out = cpo_step(&t.g, &t.b, t.c, &cfg, fvp_of(&h)).unwrap();
        assert_eq!(out.case, t.case, "{}", t.name);
        let err = max_abs_diff(&out.direction, &t.step);
        assert!(
            err < 1e-5,
            "{}: step {:?}, expected {:?}",
            t.name,
            out.direction,
            t.step
        );
        assert!(
            (out.lambda_star - t.lambda).abs() < 1e-5 && (out.nu_star - t.nu).abs() < 1e-5,
            "{}: lambda {} nu {}, expected {} {}",
            t.name,
            out.lambda_star,
            out.nu_star,
            t.lambda,
            t.nu
        );
        let gain = dot(&t.g, &t.step);
        assert!((out.expected_improve - gain).abs() < 1e-5, "{}", t.name);
    }
}

#[test]
fn omnisafe_dual_agrees_except_on_cases_1_and_2_with_r_nonzero() {
    let exact = cfg_with_kl(0.5);
    let omni = CpoConfig {
        dual: DualFormula::OmniSafe,
        ..exact
    };
    for t in hand_cases() {
        let h = diag(&t.h);
        let a = cpo_step(&t.g, &t.b, t.c, &exact, fvp_of(&h)).unwrap();
        let o = cpo_step(&t.g, &t.b, t.c, &omni, fvp_of(&h)).unwrap();
        assert_eq!(a.case, o.case, "{}", t.name);
        if !matches!(
            a.case,
            OptimCase::FeasibleRecovery | OptimCase::PartlyFeasible
        ) {
            assert_eq!(a, o, "{}", t.name);
        }
    }
    // "2: boundary crosses, constraint inactive" under OmniSafe's arithmetic: r = 0.5, s = 1.25,
    // A = 0.8, B = 0.352, r/c = -5/9. lambda_a_star = clamp(1.51, 0, -5/9) = -5/9 (torch gives
    // the upper bound), lambda_b_star = clamp(1, -5/9, inf) = 1; f_a(-5/9) = 0.818 + 0.36 >
    // f_b(1) = -1, so lambda = -5/9, nu = (lambda c - r)_+ / s = 0 and the step is
    // -1.8 H⁻¹g = (-1.8, 0): backwards, and outside the trust region.
    let (g, b) = ([1.0, 0.0], [0.5, 1.0]);
    let o = cpo_step(&g, &b, -0.9, &omni, fvp_of(&diag(&[1.0, 1.0]))).unwrap();
    assert_eq!(o.case, OptimCase::PartlyFeasible);
    assert!(
        (o.lambda_star + 5.0 / 9.0).abs() < 1e-6,
        "{}",
        o.lambda_star
    );
    assert!(o.nu_star.abs() < 1e-6, "{}", o.nu_star);
    assert!(
        max_abs_diff(&o.direction, &[-1.8, 0.0]) < 1e-5,
        "{:?}",
        o.direction
    );
}

#[test]
fn vanishing_cost_gradient_with_violation_is_case_0() {
    // b·b = 1e-8 but c >= 0, so not case 4: s ~ 1e-8 (CG's 1e-6 makes p far from b here, see
    // `cg_eps_limits_small_systems`), B = 1 - 1/(s + 1e-8) < 0: case 0, the step -nu p along
    // -b with nu = sqrt(2δ / (s + 1e-8)).
    let (g, b) = ([1.0, 0.0], [1e-4, 0.0]);
    let id = |v: &[f64]| Ok(v.to_vec());
    let out = cpo_step(&g, &b, 1.0, &cfg_with_kl(0.5), id).unwrap();
    assert_eq!(out.case, OptimCase::InfeasibleRecovery);
    assert!((out.nu_star - (1.0 / (out.s + 1e-8)).sqrt()).abs() < 1e-9 * out.nu_star);
    assert!(out.direction[0] < 0.0 && out.direction[1] == 0.0, "{out:?}");
    assert_eq!(out.lambda_star, 0.0);
}

#[test]
fn cpo_step_refuses_bad_input() {
    let id = |v: &[f64]| Ok(v.to_vec());
    let cfg = CpoConfig::default();
    let input = |r: Result<CpoStep>| matches!(r, Err(Error::Input(_)));
    assert!(input(cpo_step(&[1.0], &[1.0, 2.0], -1.0, &cfg, id)));
    assert!(input(cpo_step(&[], &[], -1.0, &cfg, id)));
    assert!(input(cpo_step(&[f64::NAN], &[1.0], -1.0, &cfg, id)));
    assert!(input(cpo_step(&[1.0], &[f64::INFINITY], -1.0, &cfg, id)));
    assert!(input(cpo_step(&[1.0], &[1.0], f64::NAN, &cfg, id)));
    let neg = |v: &[f64]| Ok(v.iter().map(|x| -x).collect());
    assert!(input(cpo_step(&[1.0], &[1.0], -1.0, &cfg, neg)));
    let bad_kl = cfg_with_kl(0.0);
    assert!(matches!(
        cpo_step(&[1.0], &[1.0], -1.0, &bad_kl, id),
        Err(Error::Config(_))
    ));
}

// ---------------------------------------------------------------- optimality, randomly

/// Checks a step of `max g·x s.t. b·x + c <= 0, ½ xᵀHx <= δ` against `points` of the region
/// (given in whitened coordinates `u`, `x = L⁻ᵀu`, `|u|² <= 2δ`): the trust region holds; if the
/// problem is feasible the step is, and no feasible point beats it; if not, no point has a
/// lower `b·x`.
fn check_optimal(
    h: &Mat,
    g: &[f64],
    b: &[f64],
    c: f64,
    delta: f64,
    points: &[Vec<f64>],
) -> std::result::Result<OptimCase, String> {
    let out = cpo_step(g, b, c, &cfg_with_kl(delta), fvp_of(h)).map_err(|e| e.to_string())?;
    let x = &out.direction;
    let tr = 0.5 * dot(x, &mat_vec(h, x));
    if tr > delta * (1.0 + 1e-6) {
        return Err(format!("{:?}: ½xᵀHx = {tr} > δ = {delta}", out.case));
    }
    let l = cholesky(h);
    // s and B of the exact solve, to know whether the problem is feasible.
    let p = from_whitened(&l, &from_whitened_t(&l, b));
    let feasible = c < 0.0 || 2.0 * delta - c * c / dot(b, &p) >= 0.0;
    let scale = 1.0 + c.abs() + b.iter().zip(x).map(|(bi, xi)| (bi * xi).abs()).sum::<f64>();
    let gscale = 1.0 + g.iter().zip(x).map(|(gi, xi)| (gi * xi).abs()).sum::<f64>();
    let (bx, gx) = (dot(b, x), dot(g, x));
    if feasible && bx + c > 1e-6 * scale {
        return Err(format!("{:?}: b·x + c = {}", out.case, bx + c));
    }
    for u in points {
        let y = from_whitened(&l, u);
        let (by, gy) = (dot(b, &y), dot(g, &y));
        if feasible && by + c <= 0.0 && gy > gx + 1e-6 * gscale {
            return Err(format!("{:?}: {y:?} has g·y {gy} > {gx}", out.case));
        }
        if !feasible && by < bx - 1e-6 * scale {
            return Err(format!("{:?}: {y:?} has b·y {by} < {bx}", out.case));
        }
    }
    Ok(out.case)
}

/// `w = L⁻¹ b` (forward substitution); `L⁻ᵀ L⁻¹ b = H⁻¹ b`.
fn from_whitened_t(l: &Mat, b: &[f64]) -> Vec<f64> {
    let n = b.len();
    let mut w = vec![0.0; n];
    for i in 0..n {
        let s: f64 = (0..i).map(|k| l[i][k] * w[k]).sum();
        w[i] = (b[i] - s) / l[i][i];
    }
    w
}

/// A polar grid of the disk of radius `radius`, boundary included.
fn disk_grid(radius: f64) -> Vec<Vec<f64>> {
    let mut pts = Vec::new();
    for i in 1..=60 {
        let rad = radius * i as f64 / 60.0;
        for j in 0..720 {
            let t = std::f64::consts::TAU * j as f64 / 720.0;
            pts.push(vec![rad * t.cos(), rad * t.sin()]);
        }
    }
    pts
}

/// Whether `g` and `b` are far enough from parallel in the `H⁻¹` metric (`A / q`; near it
/// `x - nu p` cancels and amplifies CG's error) and `B` far enough from 0 that the case is not
/// decided by round-off.
fn well_posed(h: &Mat, g: &[f64], b: &[f64], c: f64, delta: f64) -> bool {
    let l = cholesky(h);
    let (wg, wb) = (from_whitened_t(&l, g), from_whitened_t(&l, b));
    let (q, r, s) = (dot(&wg, &wg), dot(&wg, &wb), dot(&wb, &wb));
    let big_b = 2.0 * delta - c * c / s;
    (q - r * r / s) / q > 1e-2 && big_b.abs() > 1e-4 * delta
}

/// `s = bᵀH⁻¹b` exactly.
fn exact_s(h: &Mat, b: &[f64]) -> f64 {
    let w = from_whitened_t(&cholesky(h), b);
    dot(&w, &w)
}

// The subproblem is invariant under g -> k g and (b, c) -> (k b, k c) but for OmniSafe's eps
// terms (CG's `pᵀHp + 1e-6` makes its error ~1e-6 / |residual|², absolute), so the random
// problems use gradients of size ~1e4, where those terms stay below the 1e-6 tolerances, and
// c = t sqrt(2δ s): |t| > 1 gives cases 0 and 3, |t| < 1 cases 1 and 2.
proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn steps_are_optimal_on_a_2d_grid(
        m in prop::array::uniform4(-1.5f64..1.5),
        floor in 0.3f64..2.0,
        (g_norm, g_angle) in (5e3f64..1e4, 0.0..std::f64::consts::TAU),
        (b_norm, b_angle) in (5e3f64..1e4, 0.0..std::f64::consts::TAU),
        t in -2.0f64..2.0,
        delta in 0.005f64..1.0,
    ) {
        let g = [g_norm * g_angle.cos(), g_norm * g_angle.sin()];
        let b = [b_norm * b_angle.cos(), b_norm * b_angle.sin()];
        let h = vec![
            vec![m[0] * m[0] + m[1] * m[1] + floor, m[0] * m[2] + m[1] * m[3]],
            vec![m[0] * m[2] + m[1] * m[3], m[2] * m[2] + m[3] * m[3] + floor],
        ];
        let c = t * (2.0 * delta * exact_s(&h, &b)).sqrt();
        prop_assume!(well_posed(&h, &g, &b, c, delta));
        let grid = disk_grid((2.0 * delta).sqrt());
        let res = check_optimal(&h, &g, &b, c, delta, &grid);
        prop_assert!(res.is_ok(), "{:?}", res);
    }
}

#[test]
fn steps_are_optimal_against_random_points_in_6d() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let n = 6;
    let mut seen = [0usize; 5];
    let mut tried = 0;
    while tried < 400 {
        let floor = rng.random_range(0.3..2.0);
        let h = random_spd(&mut rng, n, floor);
        let g: Vec<f64> = (0..n).map(|_| rng.random_range(-1e4..1e4)).collect();
        let b: Vec<f64> = (0..n).map(|_| rng.random_range(-1e4..1e4)).collect();
        let delta = rng.random_range(0.005..1.0);
        let c = rng.random_range(-2.0..2.0) * (2.0 * delta * exact_s(&h, &b)).sqrt();
        if !well_posed(&h, &g, &b, c, delta) {
            continue;
        }
        tried += 1;
        let radius = (2.0 * delta).sqrt();
        let points: Vec<Vec<f64>> = (0..3000)
            .map(|k| {
                let u: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
                let norm = dot(&u, &u).sqrt();
                // Half on the boundary, where optima lie, half inside.
                let rad = if k % 2 == 0 {
                    radius
                } else {
                    radius * rng.random::<f64>()
                };
                u.iter().map(|x| x * rad / norm).collect()
            })
            .collect();
        match check_optimal(&h, &g, &b, c, delta, &points) {
            Ok(case) => seen[case.index() as usize] += 1,
            Err(e) => panic!("problem {tried}: {e}"),
        }
    }
    assert!(seen[..4].iter().all(|&k| k > 10), "cases seen: {seen:?}");
}

// ---------------------------------------------------------------- line search

/// A line search over `direction = (1, 2)` from losses (0, 0) with `eval`, recording the
/// fractions it tried.
fn search<F>(case: OptimCase, c: f64, mut eval: F) -> (LineSearch, Vec<f64>)
where
    F: FnMut(f64) -> (f64, f64, f64),
{
    let mut tried = Vec::new();
    let dir = [1.0, 2.0];
    let out = line_search(
        &dir,
        case,
        c,
        0.0,
        0.0,
        &CpoConfig::default(),
        |s: &[f64]| {
            let frac = s[0];
            assert!((s[1] - 2.0 * frac).abs() < 1e-15);
            tried.push(frac);
            Ok(eval(frac))
        },
    )
    .unwrap();
    (out, tried)
}

/// `(step, fraction, acceptance step, backtracks, kl)` of a line search.
fn outcome(out: LineSearch) -> (Vec<f64>, f64, usize, usize, f64) {
    (
        out.step,
        out.fraction,
        out.acceptance_step,
        out.backtracks,
        out.kl,
    )
}

/// A line search of case 3 with `c = -1` and the cost loss before at 0.
fn search_case_3<F>(dir: &[f64], reward_before: f64, cfg: &CpoConfig, eval: F) -> Result<LineSearch>
where
    F: FnMut(&[f64]) -> Result<(f64, f64, f64)>,
{
    line_search(
        dir,
        OptimCase::AllFeasible,
        -1.0,
        reward_before,
        0.0,
        cfg,
        eval,
    )
}

#[test]
fn line_search_accepts_a_good_full_step() {
    let (out, tried) = search(OptimCase::PartlyFeasible, -1.0, |_| (-1.0, 0.0, 0.001));
    assert_eq!(tried, vec![1.0]);
    assert_eq!(outcome(out), (vec![1.0, 2.0], 1.0, 1, 0, 0.001));
}

#[test]
fn line_search_backtracks_by_0_8() {
    // KL = 0.02 frac² <= 0.01 once frac <= 1/√2: 1 and 0.8 are rejected, 0.8² = 0.64 accepted.
    let (out, tried) = search(OptimCase::AllFeasible, -1.0, |f| (-f, 0.0, 0.02 * f * f));
    assert_eq!(tried.len(), 3);
    for (k, f) in tried.iter().enumerate() {
        assert!((f - 0.8f64.powi(k as i32)).abs() < 1e-12, "{tried:?}");
    }
    assert!((out.fraction - 0.64).abs() < 1e-12);
    assert_eq!((out.acceptance_step, out.backtracks), (3, 2));
    assert!(max_abs_diff(&out.step, &[0.64, 1.28]) < 1e-12);
}

#[test]
fn line_search_gives_zero_after_20_failures() {
    let (out, tried) = search(OptimCase::AllFeasible, -1.0, |_| (0.0, 0.0, 1.0));
    assert_eq!(tried.len(), 20);
    assert!((tried[19] - 0.8f64.powi(19)).abs() < 1e-15);
    assert_eq!(outcome(out), (vec![0.0, 0.0], 0.0, 0, 20, 1.0));
}

#[test]
fn line_search_rules_depend_on_the_case() {
    use OptimCase::*;
    // (name, case, c, (reward_loss, cost_loss, kl) after, accepted?)
    #[rustfmt::skip]
    let table = [
        ("reward worse, case 0: not required", InfeasibleRecovery, 1.0, (0.5, -0.1, 0.0), true),
        ("reward worse, case 1: not required", FeasibleRecovery, 1.0, (0.5, -0.1, 0.0), true),
        ("reward worse, case 2", PartlyFeasible, -1.0, (0.5, 0.0, 0.0), false),
        ("reward worse, case 3", AllFeasible, -1.0, (0.5, 0.0, 0.0), false),
        ("reward worse, case 4", NoCostGradient, -1.0, (0.5, 0.0, 0.0), false),
        ("reward unchanged, case 3", AllFeasible, -1.0, (0.0, 0.0, 0.0), true),
        ("cost rise within slack -c", AllFeasible, -0.3, (-1.0, 0.2, 0.0), true),
        ("cost rise beyond slack -c", AllFeasible, -0.3, (-1.0, 0.4, 0.0), false),
        ("violating: cost must not rise", FeasibleRecovery, 0.3, (-1.0, 0.01, 0.0), false),
        ("violating: cost falls", FeasibleRecovery, 0.3, (-1.0, -0.01, 0.0), true),
        ("kl at target", AllFeasible, -1.0, (-1.0, 0.0, 0.01), true),
        ("kl above target", AllFeasible, -1.0, (-1.0, 0.0, 0.0101), false),
    ];
    for (name, case, c, after, ok) in table {
        // Accept or reject the first trial only, to see that one decision.
        let (out, tried) = search(case, c, |f| if f == 1.0 { after } else { (9.0, 9.0, 9.0) });
        assert_eq!(out.acceptance_step == 1, ok, "{name}: {out:?}");
        assert_eq!(tried.len(), if ok { 1 } else { 20 }, "{name}");
    }
}

#[test]
fn line_search_non_finite_values() {
    // A non-finite KL retries the same fraction (OmniSafe `continue`s before decaying).
    let mut calls = 0;
    let (out, tried) = search(OptimCase::AllFeasible, -1.0, |_| {
        calls += 1;
        (-1.0, 0.0, if calls <= 2 { f64::NAN } else { 0.0 })
    });
    assert_eq!(tried, vec![1.0, 1.0, 1.0]);
    assert_eq!(
        (out.fraction, out.acceptance_step, out.backtracks),
        (1.0, 3, 2)
    );
    // A non-finite loss is rejected and decayed.
    let (out, tried) = search(OptimCase::AllFeasible, -1.0, |f| {
        (if f == 1.0 { f64::NAN } else { -1.0 }, 0.0, 0.0)
    });
    assert_eq!(tried, vec![1.0, 0.8]);
    assert_eq!(out.acceptance_step, 2);
    // A non-finite direction is never evaluated.
    let never = |_: &[f64]| -> Result<(f64, f64, f64)> { panic!("evaluated") };
    let cfg = CpoConfig::default();
    let out = search_case_3(&[f64::NAN, 1.0], 0.0, &cfg, never).unwrap();
    assert_eq!((out.step, out.acceptance_step), (vec![0.0, 0.0], 0));
}

#[test]
fn line_search_errors() {
    let cfg = CpoConfig::default();
    let failing = |_: &[f64]| -> Result<(f64, f64, f64)> { Err(Error::Input("eval".into())) };
    assert!(search_case_3(&[1.0], 0.0, &cfg, failing).is_err());
    let fine = |_: &[f64]| Ok((0.0, 0.0, 0.0));
    let r = search_case_3(&[1.0], f64::NAN, &cfg, fine);
    assert!(matches!(r, Err(Error::Input(_))));
    let bad = CpoConfig { decay: 0.0, ..cfg };
    let r = search_case_3(&[1.0], 0.0, &bad, fine);
    assert!(matches!(r, Err(Error::Config(_))));
}

#[test]
fn step_then_search_end_to_end() {
    // A quadratic model as the "policy": reward loss -g·x, cost loss b·x, KL ½xᵀHx. The line
    // search then accepts the full CPO step of case 2 (its KL is δ and b·x + c = 0, so
    // round-off may cost one backtrack).
    let h = diag(&[1.0, 1.0]);
    let (g, b, c) = ([1.0, 1.0], [1.0, 0.0], -0.5);
    let cfg = cfg_with_kl(0.5);
    let st = cpo_step(&g, &b, c, &cfg, fvp_of(&h)).unwrap();
    assert_eq!(st.case, OptimCase::PartlyFeasible);
    let ls = line_search(&st.direction, st.case, c, 0.0, 0.0, &cfg, |s: &[f64]| {
        Ok((-dot(&g, s), dot(&b, s), 0.5 * dot(s, &mat_vec(&h, s))))
    })
    .unwrap();
    assert!(ls.acceptance_step == 1 || ls.acceptance_step == 2, "{ls:?}");
    assert!(dot(&b, &ls.step) + c <= 1e-9);
}
