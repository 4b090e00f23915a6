//! floorloc: where a camera stands on a floor plan, as a gRPC service.
//!
//! `main.rs` parses the configuration and calls [`run`]; tests build an
//! [`service::App`] and call [`serve`] on a listener bound to port 0.

pub mod affinity;
pub mod auth;
pub mod cli;
pub mod config;
pub mod engine;
pub mod floorplans;
mod grpc;
pub mod infer;
pub mod metrics;
pub mod proto;
pub mod service;
pub mod session;
pub mod shutdown;
pub mod telemetry;
pub mod world;

mod server;

pub use server::{run, serve, Listeners, ServeError};
