//! Optimisers of the learning core.
//!
//! - [`adam`]: Adam with inspectable, saveable moments (the networks' optimiser).
//! - [`newton`]: projected Newton for small smooth convex problems in a box (CVPO's E-step
//!   dual).

pub mod adam;
pub mod newton;

pub use adam::{Adam, AdamConfig};
