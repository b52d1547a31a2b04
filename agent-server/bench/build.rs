//! Puts libtorch on the binaries' run-time path, as the server's build script does.
fn main() {
    // torch-sys tells its direct dependents where libtorch lives.
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
}
