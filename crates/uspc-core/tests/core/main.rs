//! Integration tests of the learning core, one binary (faster to build than one per file).

mod common;
mod compat;
mod cvpo;
mod learner;
mod point_goal;
mod smoke;
mod snapshot;
mod ssn_targets;
