//! Optimisers of the learning core.
//!
//! - [`adam`]: Adam with inspectable, saveable moments (the networks' optimiser).

pub mod adam;

pub use adam::{Adam, AdamConfig};
