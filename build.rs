//! Links Intel MKL (sequential, static, LP64) when the `mkl` feature is on. MKL comes from
//! PyPI wheels (`pip install mkl-static mkl-include`), so MKLROOT must name that prefix:
//! `bench/mkl-env.sh` sets it up. Sequential MKL because threading is ours (rayon): an
//! OpenMP pool spinning next to rayon's on the same cores halves both.
fn main() {
    println!("cargo:rerun-if-env-changed=MKLROOT");
    if std::env::var_os("CARGO_FEATURE_MKL").is_none() {
        return;
    }
    let root = match std::env::var("MKLROOT") {
        Ok(r) if !r.is_empty() => std::path::PathBuf::from(r),
        _ => panic!("feature `mkl` needs MKLROOT: run `source bench/mkl-env.sh` (installs mkl-static from PyPI into target/mkl-env)"),
    };
    let lib = root.join("lib");
    for name in ["libmkl_intel_lp64.a", "libmkl_sequential.a", "libmkl_core.a"] {
        if !lib.join(name).is_file() {
            panic!("MKLROOT={} has no lib/{name}: install mkl-static there (bench/mkl-env.sh)", root.display());
        }
    }
    // MKL's static archives reference each other in a cycle, hence the group.
    println!("cargo:rustc-link-arg=-Wl,--start-group");
    for name in ["libmkl_intel_lp64.a", "libmkl_sequential.a", "libmkl_core.a"] {
        println!("cargo:rustc-link-arg={}", lib.join(name).display());
    }
    println!("cargo:rustc-link-arg=-Wl,--end-group");
    println!("cargo:rustc-link-arg=-lpthread");
    println!("cargo:rustc-link-arg=-lm");
    println!("cargo:rustc-link-arg=-ldl");
}
