//! Integration tests of the learning core, one binary (faster to build than one per file).

// Linked for the binaries' allocator: candle allocates a buffer per op (glibc's malloc made
// these tests 2-2.7x slower).
use uspc_runtime as _;

mod common;
mod compat;
mod cvpo;
mod learner;
mod point_goal;
mod smoke;
mod snapshot;
mod ssn_targets;
