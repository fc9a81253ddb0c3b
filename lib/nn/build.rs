//! Embeds an rpath to libtorch (the venv's torch/lib) in the binaries and test binaries of every
//! crate that links it (defgrasp-nn, defgrasp-plan, train, predict, refine name this file as their
//! build script, each with torch-sys as a direct dependency so it sees DEP_TCH_LIBTORCH_LIB), and
//! links libtorch without --as-needed so libtorch_cuda.so is loaded where a GPU exists.
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch");
    }
}
