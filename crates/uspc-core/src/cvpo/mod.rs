//! CVPO (Liu et al. 2022, "Constrained Variational Policy Optimization"), as FSRL implements it.
//!
//! CVPO alternates two steps. The E-step finds a non-parametric target distribution over
//! sampled actions: per state, the reweighting of K sampled actions that maximises expected
//! reward subject to a KL bound to the current policy and to cost thresholds. Its Lagrangian
//! dual in the temperature `eta` and the multipliers `lambda` is convex and small (1 + C
//! variables), so it is solved exactly here, in f64, by [`dual::solve`]; [`dual::weights`] then
//! gives the target weights. The M-step (fitting the parametric policy to those weights under
//! its own KL trust region) and the learner that drives both steps will live in this module
//! tree too; they are not written yet.

pub mod dual;
