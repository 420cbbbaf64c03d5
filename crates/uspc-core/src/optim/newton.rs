//! Projected Newton for small, smooth, convex problems in a box `lo <= x <= hi`.
//!
//! Meant for a handful of variables with an exact Hessian (CVPO's E-step dual has 1 + C): each
//! iteration takes a damped Newton step on the variables that are free, snaps the variables that
//! sit at a bound with the gradient pushing outward onto that bound (Bertsekas 1982), and backs
//! off along the projected path `P(x + alpha d)` until Armijo's condition holds. Where no damping
//! makes the reduced Hessian positive definite, the gradient scaled by the Hessian diagonal is
//! used instead. Dense linear algebra is done by hand: the systems are tiny.

/// Value and (when asked for) derivatives of the objective at one point.
#[derive(Debug, Clone, PartialEq)]
pub struct Eval {
    /// f(x).
    pub value: f64,
    /// Gradient, one entry per variable (empty when only the value was asked for).
    pub grad: Vec<f64>,
    /// Hessian, row-major by variable (empty when only the value was asked for).
    pub hess: Vec<Vec<f64>>,
}

/// A smooth convex objective [`minimize`] can work on.
pub trait Objective {
    /// f(x) alone. May be non-finite (overflow): the line search then backs off.
    fn value(&self, x: &[f64]) -> f64;
    /// f(x) with its gradient and Hessian.
    fn eval(&self, x: &[f64]) -> Eval;
}

/// When [`minimize`] stops.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stop {
    /// Converged when the projected-gradient inf-norm is <= `tol * (1 + |f|)`.
    pub tol: f64,
    /// Newton iterations at most.
    pub max_iters: usize,
}

/// What [`minimize`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// The returned point (inside the box).
    pub x: Vec<f64>,
    /// f at `x`.
    pub value: f64,
    /// Newton steps taken.
    pub iterations: usize,
    /// Whether the projected-gradient test passed (else `max_iters` or a stalled line search).
    pub converged: bool,
    /// Projected-gradient inf-norm at `x`.
    pub grad_norm: f64,
}

/// The objective is not finite at the (projected) start point, so there is nothing to descend
/// from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NonFiniteStart;

/// Minimises `f` over the box `[lo, hi]` by projected Newton, starting from `x0` clamped into
/// the box.
///
/// `x0`, `lo` and `hi` must have one entry per variable with `lo <= hi` (not NaN); the caller
/// checks its bounds, this function only asserts them in debug builds.
///
/// # Errors
/// [`NonFiniteStart`] when `f` is not finite at the projected start.
pub fn minimize<F: Objective + ?Sized>(
    f: &F,
    x0: Vec<f64>,
    lo: &[f64],
    hi: &[f64],
    stop: &Stop,
) -> Result<Solution, NonFiniteStart> {
    debug_assert!(x0.len() == lo.len() && lo.len() == hi.len());
    debug_assert!(lo.iter().zip(hi).all(|(l, h)| l <= h));
    let mut x = x0;
    project(&mut x, lo, hi);

    let mut ev = f.eval(&x);
    if !ev.value.is_finite() {
        return Err(NonFiniteStart);
    }
    let mut iterations = 0;
    let mut converged = false;
    let mut pg = projected_grad_norm(&x, &ev.grad, lo, hi);
    let mut prev_grad: Option<Vec<f64>> = None;
    loop {
        if pg <= stop.tol * (1.0 + ev.value.abs()) {
            converged = true;
            break;
        }
        if iterations >= stop.max_iters {
            break;
        }
        let (newton, damped) = newton_direction(&x, &ev, lo, hi);
        let step = newton
            .and_then(|d| line_search(f, &x, &ev, pg, &d, lo, hi))
            .or_else(|| {
                let d = scaled_gradient_direction(&x, &ev, lo, hi);
                line_search(f, &x, &ev, pg, &d, lo, hi)
            });
        // Only where Newton sees no curvature: elsewhere its steps stay exactly as they were.
        let ridge = (prev_grad.as_deref())
            .filter(|_| damped)
            .and_then(|gp| ridge_direction(&x, &ev, gp, lo, hi))
            .and_then(|d| line_search(f, &x, &ev, pg, &d, lo, hi));
        let step = match (step, ridge) {
            (Some(a), Some(b)) => Some(if b.1.value < a.1.value { b } else { a }),
            (a, b) => a.or(b),
        };
        let Some((xn, evn)) = step else {
            // No descent left at f64 resolution: report the point as not converged.
            break;
        };
        prev_grad = Some(std::mem::take(&mut ev.grad));
        x = xn;
        ev = evn;
        iterations += 1;
        pg = projected_grad_norm(&x, &ev.grad, lo, hi);
    }
    Ok(Solution {
        x,
        value: ev.value,
        iterations,
        converged,
        grad_norm: pg,
    })
}

fn project(x: &mut [f64], lo: &[f64], hi: &[f64]) {
    for ((xj, &l), &h) in x.iter_mut().zip(lo).zip(hi) {
        *xj = xj.clamp(l, h);
    }
}

/// Inf-norm of the gradient with the components that push out of the box at a bound zeroed.
fn projected_grad_norm(x: &[f64], g: &[f64], lo: &[f64], hi: &[f64]) -> f64 {
    let mut m = 0.0_f64;
    for j in 0..x.len() {
        let pj = if x[j] <= lo[j] {
            g[j].min(0.0)
        } else if x[j] >= hi[j] {
            g[j].max(0.0)
        } else {
            g[j]
        };
        m = m.max(pj.abs());
    }
    m
}

/// Which variables sit (within a small band) at a bound with the gradient pushing outward.
///
/// The band (Bertsekas 1982) lets a variable that is numerically next to its bound be snapped
/// onto it instead of crawling there one Newton step at a time.
fn active_set(x: &[f64], g: &[f64], lo: &[f64], hi: &[f64]) -> Vec<bool> {
    let mut w = 0.0_f64;
    for j in 0..x.len() {
        w = w.max((x[j] - (x[j] - g[j]).clamp(lo[j], hi[j])).abs());
    }
    (0..x.len())
        .map(|j| {
            let band_lo = w.min(1e-9 * (1.0 + lo[j].abs()));
            let band_hi = w.min(1e-9 * (1.0 + hi[j].abs()));
            (x[j] <= lo[j] + band_lo && g[j] > 0.0) || (x[j] >= hi[j] - band_hi && g[j] < 0.0)
        })
        .collect()
}

/// Direction for an active variable: straight onto the bound it is pushed against.
fn snap(x: f64, g: f64, lo: f64, hi: f64) -> f64 {
    if g > 0.0 {
        lo - x
    } else {
        hi - x
    }
}

/// Damped Newton direction on the free variables; `None` if no damping made the reduced
/// Hessian positive definite or the result is not a descent direction. The flag says whether
/// the reduced Hessian needed damping (it has no usable curvature somewhere).
fn newton_direction(x: &[f64], ev: &Eval, lo: &[f64], hi: &[f64]) -> (Option<Vec<f64>>, bool) {
    let n = x.len();
    let active = active_set(x, &ev.grad, lo, hi);
    let free: Vec<usize> = (0..n).filter(|&j| !active[j]).collect();
    let mut d = vec![0.0; n];
    for j in 0..n {
        if active[j] {
            d[j] = snap(x[j], ev.grad[j], lo[j], hi[j]);
        }
    }
    if !free.is_empty() {
        let m = free.len();
        let scale = free
            .iter()
            .map(|&j| ev.hess[j][j].abs())
            .fold(0.0_f64, f64::max)
            .max(1.0);
        let rhs: Vec<f64> = free.iter().map(|&j| -ev.grad[j]).collect();
        // Levenberg damping: none first (pure Newton near the optimum), then growing.
        let mut solved = None;
        let mut damped = false;
        for t in 0..8 {
            damped = t > 0;
            let mu = if t == 0 {
                0.0
            } else {
                scale * 1e-12 * 100f64.powi(t - 1)
            };
            let mut a = vec![vec![0.0; m]; m];
            for (r, &jr) in free.iter().enumerate() {
                for (c, &jc) in free.iter().enumerate() {
                    a[r][c] = ev.hess[jr][jc];
                }
                a[r][r] += mu;
            }
            if let Some(sol) = cholesky_solve(&mut a, &rhs) {
                solved = Some(sol);
                break;
            }
        }
        let Some(sol) = solved else {
            return (None, true);
        };
        for (&j, v) in free.iter().zip(sol) {
            d[j] = v;
        }
        if damped {
            return (descent(d, &ev.grad), true);
        }
    }
    (descent(d, &ev.grad), false)
}

/// `d` if it is finite and points downhill along `g`.
fn descent(d: Vec<f64>, g: &[f64]) -> Option<Vec<f64>> {
    let slope: f64 = d.iter().zip(g).map(|(a, b)| a * b).sum();
    (slope < 0.0 && d.iter().all(|v| v.is_finite())).then_some(d)
}

/// Fallback direction: the gradient scaled by the Hessian diagonal, always a descent direction.
fn scaled_gradient_direction(x: &[f64], ev: &Eval, lo: &[f64], hi: &[f64]) -> Vec<f64> {
    let active = active_set(x, &ev.grad, lo, hi);
    scaled_direction(x, ev, &active, &ev.grad, lo, hi)
}

/// `-step` scaled by the Hessian diagonal on the free variables, and straight onto its bound
/// for each variable in `active`.
fn scaled_direction(
    x: &[f64],
    ev: &Eval,
    active: &[bool],
    step: &[f64],
    lo: &[f64],
    hi: &[f64],
) -> Vec<f64> {
    let n = x.len();
    let scale = (0..n)
        .map(|j| ev.hess[j][j].abs())
        .fold(0.0_f64, f64::max)
        .max(1.0);
    (0..n)
        .map(|j| {
            if active[j] {
                snap(x[j], ev.grad[j], lo[j], hi[j])
            } else {
                -step[j] / ev.hess[j][j].max(1e-12 * scale)
            }
        })
        .collect()
}

/// Direction along a kink, tried when the reduced Hessian needed damping and the last step
/// flipped the gradient (`g . g_prev < 0`).
///
/// Where the curvature sits in a band far thinner than any step (a tiny temperature makes the
/// objective piecewise linear to f64), Newton and scaled-gradient steps zigzag across the kink
/// and crawl along it. The least-norm convex combination of the two gradients is the descent
/// direction along the ridge (a two-element bundle, as in bundle methods for nonsmooth
/// problems); it is scaled like [`scaled_gradient_direction`].
fn ridge_direction(x: &[f64], ev: &Eval, gp: &[f64], lo: &[f64], hi: &[f64]) -> Option<Vec<f64>> {
    let active = active_set(x, &ev.grad, lo, hi);
    let free = |j: &usize| !active[*j];
    let n = x.len();
    let dot = |a: &[f64], b: &[f64]| (0..n).filter(free).map(|j| a[j] * b[j]).sum::<f64>();
    let g = &ev.grad;
    if dot(g, gp) >= 0.0 {
        return None;
    }
    // min_t |t g + (1 - t) gp|^2 over [0, 1].
    let diff: Vec<f64> = g.iter().zip(gp).map(|(a, b)| a - b).collect();
    let dd = dot(&diff, &diff);
    let t = if dd > 0.0 {
        (-dot(gp, &diff) / dd).clamp(0.0, 1.0)
    } else {
        return None;
    };
    let bundle: Vec<f64> = g
        .iter()
        .zip(gp)
        .map(|(a, b)| t * a + (1.0 - t) * b)
        .collect();
    descent(scaled_direction(x, ev, &active, &bundle, lo, hi), g)
}

/// Solves `a y = b` for symmetric `a` by Cholesky; `None` if `a` is not clearly positive
/// definite.
fn cholesky_solve(a: &mut [Vec<f64>], b: &[f64]) -> Option<Vec<f64>> {
    let m = b.len();
    let max_diag = (0..m).map(|i| a[i][i].abs()).fold(0.0_f64, f64::max);
    // Pivots below this are rounding noise of a singular matrix, not curvature.
    let floor = 1e-13 * max_diag;
    for j in 0..m {
        let s = a[j][j] - a[j][..j].iter().map(|v| v * v).sum::<f64>();
        if !(s > floor && s > 0.0) {
            return None;
        }
        let l = s.sqrt();
        a[j][j] = l;
        for i in j + 1..m {
            let t = a[i][j]
                - a[i][..j]
                    .iter()
                    .zip(&a[j][..j])
                    .map(|(x, y)| x * y)
                    .sum::<f64>();
            a[i][j] = t / l;
        }
    }
    let mut y = b.to_vec();
    for i in 0..m {
        for k in 0..i {
            y[i] -= a[i][k] * y[k];
        }
        y[i] /= a[i][i];
    }
    for i in (0..m).rev() {
        for k in i + 1..m {
            y[i] -= a[k][i] * y[k];
        }
        y[i] /= a[i][i];
    }
    y.iter().all(|v| v.is_finite()).then_some(y)
}

/// Backtracking Armijo search along the projected path `P(x + alpha d)`.
///
/// When the decrease is below what f64 can resolve in f, a step is still taken if it shrinks
/// the projected gradient: near a sharply curved optimum (tiny eta) that is the only signal.
fn line_search<F: Objective + ?Sized>(
    f: &F,
    x: &[f64],
    ev: &Eval,
    pg: f64,
    d: &[f64],
    lo: &[f64],
    hi: &[f64],
) -> Option<(Vec<f64>, Eval)> {
    const SIGMA: f64 = 1e-4;
    let noise = 64.0 * f64::EPSILON * (1.0 + ev.value.abs());
    let mut alpha = 1.0;
    for _ in 0..64 {
        let mut xn: Vec<f64> = x.iter().zip(d).map(|(a, b)| a + alpha * b).collect();
        project(&mut xn, lo, hi);
        if xn == x {
            return None;
        }
        let moved: f64 = xn
            .iter()
            .zip(x)
            .zip(&ev.grad)
            .map(|((a, b), g)| (a - b) * g)
            .sum();
        let fv = f.value(&xn);
        if fv.is_finite() {
            if fv <= ev.value + SIGMA * moved && moved < 0.0 {
                let full = f.eval(&xn);
                return Some((xn, full));
            }
            if fv <= ev.value + noise {
                let full = f.eval(&xn);
                if projected_grad_norm(&xn, &full.grad, lo, hi) < pg {
                    return Some((xn, full));
                }
            }
        }
        alpha *= 0.5;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `f(x) = 0.5 x'Ax - b'x` for symmetric positive definite `a`.
    struct Quadratic {
        a: Vec<Vec<f64>>,
        b: Vec<f64>,
    }

    impl Objective for Quadratic {
        fn value(&self, x: &[f64]) -> f64 {
            let mut v = 0.0;
            for (i, row) in self.a.iter().enumerate() {
                let ax: f64 = row.iter().zip(x).map(|(a, x)| a * x).sum();
                v += 0.5 * x[i] * ax - self.b[i] * x[i];
            }
            v
        }

        fn eval(&self, x: &[f64]) -> Eval {
            let grad = self
                .a
                .iter()
                .zip(&self.b)
                .map(|(row, bi)| row.iter().zip(x).map(|(a, x)| a * x).sum::<f64>() - bi)
                .collect();
            Eval {
                value: self.value(x),
                grad,
                hess: self.a.clone(),
            }
        }
    }

    const STOP: Stop = Stop {
        tol: 1e-10,
        max_iters: 50,
    };

    #[test]
    fn quadratics_in_a_box_reach_their_known_minimum() {
        let coupled = vec![vec![2.0, 1.0], vec![1.0, 2.0]];
        // (name, a, b, lo, hi, start, expected minimiser)
        #[allow(clippy::type_complexity)]
        let cases: Vec<(
            &str,
            Vec<Vec<f64>>,
            Vec<f64>,
            [f64; 2],
            [f64; 2],
            Vec<f64>,
            [f64; 2],
        )> = vec![
            (
                "interior optimum",
                vec![vec![2.0, 0.0], vec![0.0, 4.0]],
                vec![2.0, 4.0],
                [-5.0, -5.0],
                [5.0, 5.0],
                vec![0.0, 0.0],
                [1.0, 1.0],
            ),
            (
                "both variables at a bound",
                vec![vec![2.0, 0.0], vec![0.0, 2.0]],
                vec![6.0, -4.0],
                [0.0, 0.0],
                [1.0, 1.0],
                vec![0.5, 0.5],
                [1.0, 0.0],
            ),
            (
                // Unconstrained minimiser (4, -4); with x1 >= 0 the optimum is (2, 0).
                "coupled, one bound active",
                coupled.clone(),
                vec![4.0, -4.0],
                [0.0, 0.0],
                [10.0, 10.0],
                vec![5.0, 5.0],
                [2.0, 0.0],
            ),
            (
                "start outside the box is clamped",
                coupled,
                vec![4.0, -4.0],
                [0.0, 0.0],
                [10.0, 10.0],
                vec![-3.0, 40.0],
                [2.0, 0.0],
            ),
        ];
        for (name, a, b, lo, hi, x0, want) in cases {
            let f = Quadratic { a, b };
            let sol = minimize(&f, x0, &lo, &hi, &STOP).expect(name);
            assert!(sol.converged, "{name}: {sol:?}");
            assert!(sol.iterations <= 5, "{name}: {sol:?}");
            for (j, (&x, w)) in sol.x.iter().zip(want).enumerate() {
                assert!((x - w).abs() < 1e-9, "{name}: x[{j}] = {x}, expected {w}");
                assert!(
                    (lo[j]..=hi[j]).contains(&x),
                    "{name}: x[{j}] = {x} left the box"
                );
            }
            assert_eq!(sol.value, f.value(&sol.x), "{name}");
            assert!(
                sol.grad_norm <= STOP.tol * (1.0 + sol.value.abs()),
                "{name}"
            );
        }
    }

    #[test]
    fn interior_quadratic_takes_one_pure_newton_step() {
        let f = Quadratic {
            a: vec![vec![3.0, 1.0], vec![1.0, 2.0]],
            b: vec![1.0, -1.0],
        };
        let sol = minimize(&f, vec![0.0, 0.0], &[-10.0; 2], &[10.0; 2], &STOP).unwrap();
        // A^-1 b = (1/5) [[2, -1], [-1, 3]] (1, -1) = (0.6, -0.8).
        assert!(sol.converged && sol.iterations == 1, "{sol:?}");
        assert!((sol.x[0] - 0.6).abs() < 1e-12 && (sol.x[1] + 0.8).abs() < 1e-12);
    }

    #[test]
    fn stops_at_max_iters_and_rejects_a_non_finite_start() {
        let f = Quadratic {
            a: vec![vec![1.0]],
            b: vec![1.0],
        };
        let none = Stop {
            tol: 0.0,
            max_iters: 0,
        };
        let sol = minimize(&f, vec![7.0], &[-2.0], &[2.0], &none).unwrap();
        assert_eq!(
            (sol.x.clone(), sol.iterations, sol.converged),
            (vec![2.0], 0, false)
        );
        assert_eq!(sol.grad_norm, 1.0);
        struct Overflowing;
        impl Objective for Overflowing {
            fn value(&self, _: &[f64]) -> f64 {
                f64::INFINITY
            }
            fn eval(&self, x: &[f64]) -> Eval {
                Eval {
                    value: f64::INFINITY,
                    grad: vec![0.0; x.len()],
                    hess: vec![vec![1.0; x.len()]; x.len()],
                }
            }
        }
        assert_eq!(
            minimize(&Overflowing, vec![0.0], &[-1.0], &[1.0], &STOP),
            Err(NonFiniteStart)
        );
    }

    #[test]
    fn cholesky_solves_positive_definite_and_refuses_singular_systems() {
        let mut a = vec![vec![4.0, 2.0], vec![2.0, 3.0]];
        let y = cholesky_solve(&mut a, &[2.0, 1.0]).expect("positive definite");
        // [[4, 2], [2, 3]]^-1 (2, 1) = (1/8) [[3, -2], [-2, 4]] (2, 1) = (0.5, 0).
        assert!((y[0] - 0.5).abs() < 1e-15 && y[1].abs() < 1e-15, "{y:?}");
        let mut singular = vec![vec![1.0, 1.0], vec![1.0, 1.0]];
        assert_eq!(cholesky_solve(&mut singular, &[1.0, 1.0]), None);
        let mut indefinite = vec![vec![1.0, 0.0], vec![0.0, -1.0]];
        assert_eq!(cholesky_solve(&mut indefinite, &[1.0, 1.0]), None);
    }
}
