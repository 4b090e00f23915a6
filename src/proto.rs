//! The generated floorloc.v1 API: messages, clients and server traits.
//! Public for clients (the CLI, tests, the load generator); the service's
//! inner layers never see these types, only grpc/ converts them.

#![allow(clippy::all, clippy::pedantic, missing_docs)]

tonic::include_proto!("floorloc.v1");

/// Descriptor set of the proto files, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/floorloc_descriptor.bin"));
