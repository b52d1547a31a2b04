//! ResWM agent server: a gRPC service that acts with, stores data for and trains a
//! residual-action world model.
pub mod auth;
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

/// libtorch's RNG is process-global: tests that seed it and expect exact results
/// hold this lock so that tests running beside them cannot draw from it meanwhile.
#[cfg(test)]
pub(crate) fn torch_rng_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}
