//! CVPO (Liu et al. 2022, "Constrained Variational Policy Optimization"), as FSRL implements it.
//!
//! CVPO alternates two steps. The E-step finds a non-parametric target distribution over
//! sampled actions: per state, the reweighting of K sampled actions that maximises expected
//! reward subject to a KL bound to the current policy and to cost thresholds. Its Lagrangian
//! dual in the temperature `eta` and the multipliers `lambda` is convex and small (1 + C
//! variables), so it is solved exactly here, in f64, by [`dual::solve`]; [`dual::weights`] then
//! gives the target weights. [`gaussian`] is the stochastic actor and [`mstep`] fits it to those
//! weights under decoupled KL bounds (mean and std), with FSRL's clipped multipliers; its std
//! bound is not yet held tightly (see its tests). The learner that drives both steps (critics
//! with n-step returns, the surrogate in the E-step) is not written yet: `cvpo`, `ucb-cvpo`
//! and `uspc-cvpo` are not selectable until it is.

pub mod dual;
pub mod gaussian;
pub mod mstep;
