//! ResWM agent server: a gRPC service that acts with, stores data for and trains a
//! residual-action world model.
pub mod config;
pub mod error;
pub mod model;
pub mod spec;

/// Generated from proto/reswm/v1/agent.proto.
pub mod pb {
    tonic::include_proto!("reswm.v1");
}
pub mod engine;
pub mod learn;
pub mod service;
pub mod stats;
