//! The uspc service layers around uspc-core: store (SQLite), later the gRPC service and dashboard.
pub mod dashboard;
pub mod store;
