//! CVPO (Liu et al. 2022, "Constrained Variational Policy Optimization"), as FSRL implements it.
//!
//! CVPO alternates two steps. The E-step finds a non-parametric target distribution over
//! sampled actions: per state, the reweighting of K sampled actions that maximises expected
//! reward subject to a KL bound to the current policy and to cost thresholds. Its Lagrangian
//! dual in the temperature `eta` and the multipliers `lambda` is convex and small (1 + C
//! variables), so it is solved exactly here, in f64, by [`dual::solve`]; [`dual::weights`] then
//! gives the target weights. [`gaussian`] is the stochastic actor and [`mstep`] fits it to those
//! weights under decoupled KL bounds (mean and std): FSRL's clipped multipliers plus a
//! trust-region safeguard that halves the step back towards the old policy while a bound is
//! exceeded by more than 1.5x (FSRL's multipliers alone let the std KL reach ~38x its bound).
//! [`learner`] ties it together: n-step critics, the pluggable cost surrogate in the E-step
//! (`cvpo`: one critic, `ucb-cvpo`: ensemble UCB, `uspc-cvpo`: the safe set network).

pub mod dual;
pub mod gaussian;
pub mod learner;
pub mod mstep;
