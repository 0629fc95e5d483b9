//! Links Intel MKL (sequential, static, LP64) into every x86-64 Linux build and sets
//! `cfg(msg_mkl)`, which selects the MKL GEMMs (f32, and bf16 on AMX) in `src/model`.
//! Sequential MKL because threading is ours (rayon): an OpenMP pool spinning next to
//! rayon's on the same cores halves both.
//!
//! Where MKL comes from, first found wins:
//! 1. `MKLROOT` naming an install with `lib/libmkl_{intel_lp64,sequential,core}.a`;
//! 2. the cache, `MSG_MKL_CACHE` or `$CARGO_HOME/msg-server-mkl/<version>` (outside
//!    `target/`, so `cargo clean` and clean clones on one machine do not fetch again);
//! 3. PyPI: `build/fetch_mkl.py` downloads the pinned mkl-static wheel (about 250 MB), checks
//!    its sha256 and unpacks the three archives (about 650 MB) into the cache.
//!
//! When none works (offline, no python3, another OS or CPU), or `MSG_NO_MKL=1`, it prints a
//! cargo warning and the build is the portable one (candle's gemm; bf16 refused on the CPU);
//! with `MSG_REQUIRE_MKL=1` (CI, the Dockerfile) that is an error instead.
//!
//! With MKL it also links oneDNN where the system has it (Debian's libdnnl-dev, or
//! `DNNL_ROOT`), setting `cfg(msg_dnnl)`: MKL keeps AVX-512 for Intel CPUs, oneDNN does not
//! (see src/model/kernels/onednn.rs). `MSG_NO_DNNL=1` leaves it out; a build without it warns, or
//! fails with `MSG_REQUIRE_DNNL=1` (CI, the Dockerfile).

use std::path::{Path, PathBuf};
use std::process::Command;

const MKL_VERSION: &str = "2026.2.0";
/// sha256 of mkl_static-2026.2.0-py2.py3-none-manylinux_2_28_x86_64.whl, as PyPI lists it.
const MKL_WHEEL_SHA256: &str = "090e439bf202b45579c75d2ba50ff7ead05752d553a06aba79c3ed2b5247921b";
const ARCHIVES: [&str; 3] = ["libmkl_intel_lp64.a", "libmkl_sequential.a", "libmkl_core.a"];

fn main() {
    println!("cargo::rustc-check-cfg=cfg(msg_mkl)");
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=build/fetch_mkl.py");
    for var in ["MSG_NO_MKL", "MSG_REQUIRE_MKL", "MKLROOT", "MSG_MKL_CACHE", "MSG_MKL_INDEX", "CARGO_HOME"] {
        println!("cargo:rerun-if-env-changed={var}");
    }
    println!("cargo::rustc-check-cfg=cfg(msg_dnnl)");
    for var in ["MSG_NO_DNNL", "MSG_REQUIRE_DNNL", "DNNL_ROOT"] {
        println!("cargo:rerun-if-env-changed={var}");
    }
    match find_or_fetch() {
        Ok(lib) => {
            link(&lib);
            match find_dnnl() {
                Ok(dir) => link_dnnl(&dir),
                Err(why) if env_flag("MSG_REQUIRE_DNNL") => {
                    panic!("MSG_REQUIRE_DNNL is set but oneDNN is unavailable: {why}")
                }
                Err(why) => println!(
                    "cargo:warning=f32 GEMMs on MKL only ({why}): MKL runs its AVX-512 kernels on Intel \
                     CPUs only, so on AMD CPUs with AVX-512 the f32 model is about 2x slower; `apt install \
                     libdnnl-dev` (oneDNN) and rebuild; see docs/performance.md"
                ),
            }
        }
        Err(why) if env_flag("MSG_REQUIRE_MKL") => panic!("MSG_REQUIRE_MKL is set but MKL is unavailable: {why}"),
        Err(why) => println!(
            "cargo:warning=portable build without MKL ({why}): slower backbone, --precision bf16 \
             refused on the CPU; see docs/performance.md"
        ),
    }
}

/// Set and neither empty nor "0".
fn env_flag(name: &str) -> bool {
    std::env::var_os(name).is_some_and(|v| !v.is_empty() && v != "0")
}

fn find_or_fetch() -> Result<PathBuf, String> {
    if env_flag("MSG_NO_MKL") {
        return Err("MSG_NO_MKL is set".into());
    }
    let os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_default();
    if os != "linux" || arch != "x86_64" {
        return Err(format!("PyPI's static MKL is for x86_64 Linux, not {arch} {os}"));
    }
    if let Some(root) = std::env::var_os("MKLROOT").filter(|r| !r.is_empty()) {
        let lib = Path::new(&root).join("lib");
        if has_archives(&lib) {
            return Ok(lib);
        }
        println!(
            "cargo:warning=MKLROOT={} has no lib/libmkl_core.a (and the sequential LP64 archives): using the cached or fetched MKL",
            Path::new(&root).display()
        );
    }
    let cache = cache_dir()?;
    let lib = cache.join("lib");
    if has_archives(&lib) {
        return Ok(lib);
    }
    fetch(&cache)?;
    if has_archives(&lib) {
        Ok(lib)
    } else {
        Err(format!("{} lacks the MKL archives after fetching", lib.display()))
    }
}

fn cache_dir() -> Result<PathBuf, String> {
    if let Some(dir) = std::env::var_os("MSG_MKL_CACHE").filter(|d| !d.is_empty()) {
        return Ok(PathBuf::from(dir).join(MKL_VERSION));
    }
    let cargo_home = std::env::var_os("CARGO_HOME")
        .filter(|d| !d.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cargo")))
        .ok_or("neither CARGO_HOME nor HOME is set, so there is no cache directory")?;
    Ok(cargo_home.join("msg-server-mkl").join(MKL_VERSION))
}

fn has_archives(lib: &Path) -> bool {
    ARCHIVES.iter().all(|a| lib.join(a).is_file())
}

fn fetch(cache: &Path) -> Result<(), String> {
    let script = Path::new(&std::env::var("CARGO_MANIFEST_DIR").map_err(|e| e.to_string())?).join("build/fetch_mkl.py");
    let index = std::env::var("MSG_MKL_INDEX").unwrap_or_else(|_| "https://pypi.org".into());
    let out = Command::new("python3")
        .arg(&script)
        .args([MKL_VERSION, MKL_WHEEL_SHA256])
        .arg(cache)
        .arg(&index)
        .output()
        .map_err(|e| format!("cannot run python3 to fetch mkl-static {MKL_VERSION} from PyPI: {e}"))?;
    if out.status.success() {
        return Ok(());
    }
    let stderr = String::from_utf8_lossy(&out.stderr);
    let why = stderr.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("no message");
    Err(format!("fetching mkl-static {MKL_VERSION} from {index} failed: {why}"))
}

fn link(lib: &Path) {
    println!("cargo:rustc-cfg=msg_mkl");
    // A deleted cache must fetch again rather than fail at link time.
    for a in ARCHIVES {
        println!("cargo:rerun-if-changed={}", lib.join(a).display());
    }
    // MKL's static archives reference each other in a cycle, hence the group.
    println!("cargo:rustc-link-arg=-Wl,--start-group");
    for a in ARCHIVES {
        println!("cargo:rustc-link-arg={}", lib.join(a).display());
    }
    println!("cargo:rustc-link-arg=-Wl,--end-group");
    for l in ["-lpthread", "-lm", "-ldl"] {
        println!("cargo:rustc-link-arg={l}");
    }
}

/// Where oneDNN's shared library is: `DNNL_ROOT/lib`, else the system's library folders
/// (Debian's libdnnl-dev). Only its `dnnl_sgemm` is used (see src/model/kernels/onednn.rs).
fn find_dnnl() -> Result<(PathBuf, String), String> {
    if env_flag("MSG_NO_DNNL") {
        return Err("MSG_NO_DNNL is set".into());
    }
    let mut dirs: Vec<PathBuf> = Vec::new();
    if let Some(root) = std::env::var_os("DNNL_ROOT").filter(|r| !r.is_empty()) {
        dirs.push(Path::new(&root).join("lib"));
        dirs.push(Path::new(&root).join("lib64"));
    }
    dirs.extend(["/usr/lib/x86_64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/lib"].map(PathBuf::from));
    for dir in dirs {
        for file in ["libdnnl.so", "libdnnl.so.3", "libdnnl.so.2"] {
            if dir.join(file).exists() {
                return Ok((dir, file.to_string()));
            }
        }
    }
    Err("oneDNN's libdnnl.so is neither under DNNL_ROOT nor in the system's library folders".into())
}

fn link_dnnl((dir, file): &(PathBuf, String)) {
    println!("cargo:rustc-cfg=msg_dnnl");
    println!("cargo:rerun-if-changed={}", dir.join(file).display());
    println!("cargo:rustc-link-search=native={}", dir.display());
    println!("cargo:rustc-link-arg=-l:{file}");
    if !dir.starts_with("/usr/lib") && !dir.starts_with("/lib") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
}
