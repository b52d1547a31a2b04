//! Generates the gRPC code from proto/ and puts libtorch on the binary's run-time path.
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?).join("..");
    let proto = root.join("proto/reswm/v1/agent.proto");
    println!("cargo:rerun-if-changed={}", proto.display());
    // A protoc that ships inside a crate: nothing to install on the machine.
    std::env::set_var("PROTOC", protoc_bin_vendored::protoc_bin_path()?);
    tonic_prost_build::configure().compile_protos(&[proto], &[root.join("proto")])?;

    // torch-sys tells its direct dependents where libtorch lives; an rpath means
    // `cargo run` and the test binaries work without LD_LIBRARY_PATH.
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
    Ok(())
}
