//! With the `mkl` feature, records MKL's library folder as a run-time search path, so the
//! binary finds `libiomp5.so` (Intel OpenMP, from the `intel-openmp` wheel) without
//! LD_LIBRARY_PATH.
fn main() {
    println!("cargo:rerun-if-env-changed=MKLROOT");
    if std::env::var_os("CARGO_FEATURE_MKL").is_some() {
        if let Ok(root) = std::env::var("MKLROOT") {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{root}/lib");
        }
    }
}
