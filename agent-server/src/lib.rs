//! ResWM agent server: a gRPC service that acts with, stores data for and trains a
//! residual-action world model.
pub mod agent;
pub mod auth;
pub mod board;
pub mod checkpoint;
pub mod config;
pub mod control;
pub mod engine;
pub mod error;
pub mod folder_lock;
pub mod learn;
pub mod model;
pub mod publish;
pub mod rng;
pub mod server;
pub mod service;
pub mod spec;
pub mod stats;
pub mod torch_threads;

/// Generated from proto/reswm/v1/agent.proto.
pub mod pb {
    tonic::include_proto!("reswm.v1");
}

/// Makes glibc keep freed tensor memory for reuse. By default it hands blocks above a
/// threshold straight back to the kernel, and a training step frees and reallocates
/// hundreds of MB of tensors, which then come back as fresh pages: faulted in, zeroed and
/// charged to the memory cgroup, a large share of a pixel step's CPU time (README, Speed).
/// Blocks up to 32 MiB (glibc's maximum) are served from the heap, and the heap is trimmed
/// only past 1 GiB free. Call first thing in `main`.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called before other threads exist.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

/// libtorch's RNG is process-global: tests that seed it and expect exact results
/// hold this lock so that tests running beside them cannot draw from it meanwhile.
#[cfg(test)]
pub(crate) fn torch_rng_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}
