//! Generated messages, server and client of `uspc.v1` (see `proto/uspc/v1/uspc.proto`).

#![allow(missing_docs, clippy::all, clippy::pedantic)]

tonic::include_proto!("uspc.v1");

/// Encoded descriptor set of the protos, served by the reflection service.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("uspc_descriptor");
