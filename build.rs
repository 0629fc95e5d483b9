//! Links Intel MKL (sequential, static, LP64) into every x86-64 Linux build and sets
//! `cfg(msg_mkl)`, which selects the MKL GEMMs (f32, and bf16 on AMX) in `src/model`.
//! Sequential MKL because threading is ours (rayon): an OpenMP pool spinning next to
//! rayon's on the same cores halves both.
//!
//! Where MKL comes from, first found wins:
//! 1. `MKLROOT` naming an install with `lib/libmkl_{intel_lp64,sequential,core}.a`;
//! 2. the cache, `MSG_MKL_CACHE` or `$CARGO_HOME/msg-server-mkl/<version>` (outside
//!    `target/`, so `cargo clean` and clean clones on one machine do not fetch again);
//! 3. PyPI: `build/fetch_wheel.py` downloads the pinned mkl-static wheel (about 250 MB), checks
//!    its sha256 and unpacks the three archives (about 650 MB) into the cache.
//!
//! When none works (offline, no python3, another OS or CPU), or `MSG_NO_MKL=1`, it prints a
//! cargo warning and the build is the portable one (candle's gemm; bf16 refused on the CPU);
//! with `MSG_REQUIRE_MKL=1` (CI, the Dockerfile) that is an error instead.
//!
//! With MKL it also links oneDNN, setting `cfg(msg_dnnl)`: MKL keeps AVX-512 for Intel CPUs,
//! oneDNN does not (see src/model/kernels/onednn.rs). Where oneDNN comes from, first found
//! wins: `DNNL_ROOT`; the cache (`MSG_DNNL_CACHE` or `$CARGO_HOME/msg-server-dnnl/<version>`);
//! PyPI's CPU-only build (the pinned onednn-cpu-gomp wheel, 39 MB, sha256-checked, its
//! `libdnnl.so.3` kept in the cache), so a fresh machine needs no apt step; the system's
//! (Debian's libdnnl-dev) when that fetch fails. The binary finds the library through its
//! rpath: its own folder, then the cache. `MSG_NO_DNNL=1` leaves it out; a build without it
//! warns, or fails with `MSG_REQUIRE_DNNL=1` (CI, the Dockerfile). `MSG_PYPI_INDEX` names
//! another package index for both fetches.

use std::path::{Path, PathBuf};
use std::process::Command;

const MKL_VERSION: &str = "2026.2.0";
/// sha256 of mkl_static-2026.2.0-py2.py3-none-manylinux_2_28_x86_64.whl, as PyPI lists it.
const MKL_WHEEL_SHA256: &str = "090e439bf202b45579c75d2ba50ff7ead05752d553a06aba79c3ed2b5247921b";
const ARCHIVES: [&str; 3] = ["libmkl_intel_lp64.a", "libmkl_sequential.a", "libmkl_core.a"];
/// onednn-cpu-gomp 2023.2.0 is oneDNN 3.2, GNU OpenMP runtime, no SYCL device needed.
const DNNL_VERSION: &str = "2023.2.0";
/// sha256 of onednn_cpu_gomp-2023.2.0-py2.py3-none-manylinux1_x86_64.whl, as PyPI lists it.
const DNNL_WHEEL_SHA256: &str = "2f22a54d6a890ed14bfa185d42a4be65d8b5b1df85dc1f0f3a9abe31620416fb";
const DNNL_LIB: &str = "libdnnl.so.3";

fn main() {
    println!("cargo::rustc-check-cfg=cfg(msg_mkl)");
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=build/fetch_wheel.py");
    for var in ["MSG_NO_MKL", "MSG_REQUIRE_MKL", "MKLROOT", "MSG_MKL_CACHE", "MSG_PYPI_INDEX", "CARGO_HOME"] {
        println!("cargo:rerun-if-env-changed={var}");
    }
    println!("cargo::rustc-check-cfg=cfg(msg_dnnl)");
    for var in ["MSG_NO_DNNL", "MSG_REQUIRE_DNNL", "DNNL_ROOT", "MSG_DNNL_CACHE"] {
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
                     CPUs only, so on AMD CPUs the f32 model is up to 2x slower; rebuild where PyPI is \
                     reachable, or `apt install libdnnl-dev`; see docs/development.md"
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
    cache_dir_of("MSG_MKL_CACHE", "msg-server-mkl", MKL_VERSION)
}

/// `$VAR/<version>` where VAR is set, else `$CARGO_HOME/<folder>/<version>`.
fn cache_dir_of(var: &str, folder: &str, version: &str) -> Result<PathBuf, String> {
    if let Some(dir) = std::env::var_os(var).filter(|d| !d.is_empty()) {
        return Ok(PathBuf::from(dir).join(version));
    }
    let cargo_home = std::env::var_os("CARGO_HOME")
        .filter(|d| !d.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cargo")))
        .ok_or("neither CARGO_HOME nor HOME is set, so there is no cache directory")?;
    Ok(cargo_home.join(folder).join(version))
}

fn has_archives(lib: &Path) -> bool {
    ARCHIVES.iter().all(|a| lib.join(a).is_file())
}

fn fetch(cache: &Path) -> Result<(), String> {
    fetch_wheel("mkl-static", MKL_VERSION, MKL_WHEEL_SHA256, cache, &ARCHIVES)
}

/// `build/fetch_wheel.py`: the pinned wheel's `files` into `dest/lib`, whole or not at all.
fn fetch_wheel(project: &str, version: &str, sha256: &str, dest: &Path, files: &[&str]) -> Result<(), String> {
    let script =
        Path::new(&std::env::var("CARGO_MANIFEST_DIR").map_err(|e| e.to_string())?).join("build/fetch_wheel.py");
    let index = std::env::var("MSG_PYPI_INDEX").unwrap_or_else(|_| "https://pypi.org".into());
    let out = Command::new("python3")
        .arg(&script)
        .args([project, version, sha256])
        .arg(dest)
        .arg(&index)
        .args(files)
        .output()
        .map_err(|e| format!("cannot run python3 to fetch {project} {version} from PyPI: {e}"))?;
    if out.status.success() {
        return Ok(());
    }
    let stderr = String::from_utf8_lossy(&out.stderr);
    let why = stderr.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("no message");
    Err(format!("fetching {project} {version} from {index} failed: {why}"))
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

/// Where oneDNN's shared library is, as (folder, file name): `DNNL_ROOT`, the cache, PyPI,
/// else the system's library folders. Only its `dnnl_sgemm` and `dnnl_version` are used (see
/// src/model/kernels/onednn.rs), which 2.x and 3.x share.
fn find_dnnl() -> Result<(PathBuf, String), String> {
    if env_flag("MSG_NO_DNNL") {
        return Err("MSG_NO_DNNL is set".into());
    }
    const NAMES: [&str; 3] = ["libdnnl.so", "libdnnl.so.3", "libdnnl.so.2"];
    if let Some(root) = std::env::var_os("DNNL_ROOT").filter(|r| !r.is_empty()) {
        let root = PathBuf::from(root);
        if let Some(found) = find_in(&[root.join("lib"), root.join("lib64")], &NAMES) {
            return Ok(found);
        }
        println!(
            "cargo:warning=DNNL_ROOT={} has no lib/libdnnl.so*: using the cached, fetched or system oneDNN",
            root.display()
        );
    }
    // Why neither the cache nor PyPI gave it; the system's copy is the last resort.
    let why = match cache_dir_of("MSG_DNNL_CACHE", "msg-server-dnnl", DNNL_VERSION) {
        Ok(cache) => {
            let lib = cache.join("lib");
            if lib.join(DNNL_LIB).is_file() {
                return Ok((lib, DNNL_LIB.into()));
            }
            match fetch_wheel("onednn-cpu-gomp", DNNL_VERSION, DNNL_WHEEL_SHA256, &cache, &[DNNL_LIB]) {
                Ok(()) if lib.join(DNNL_LIB).is_file() => return Ok((lib, DNNL_LIB.into())),
                Ok(()) => format!("{} lacks {DNNL_LIB} after fetching", lib.display()),
                Err(why) => why,
            }
        }
        Err(why) => why,
    };
    let system = ["/usr/lib/x86_64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/lib"].map(PathBuf::from);
    match find_in(&system, &NAMES) {
        Some(found) => {
            println!("cargo:warning=oneDNN from {} ({why})", found.0.join(&found.1).display());
            Ok(found)
        }
        None => Err(format!("{why}; and no libdnnl.so in the system's library folders")),
    }
}

fn find_in(dirs: &[PathBuf], names: &[&str]) -> Option<(PathBuf, String)> {
    dirs.iter().find_map(|dir| names.iter().find(|n| dir.join(n).exists()).map(|n| (dir.clone(), n.to_string())))
}

fn link_dnnl((dir, file): &(PathBuf, String)) {
    println!("cargo:rustc-cfg=msg_dnnl");
    println!("cargo:rerun-if-changed={}", dir.join(file).display());
    println!("cargo:rustc-link-search=native={}", dir.display());
    println!("cargo:rustc-link-arg=-l:{file}");
    if !dir.starts_with("/usr/lib") && !dir.starts_with("/lib") {
        // Its own folder first, so a binary shipped with libdnnl.so.3 beside it finds that
        // one; then where the build found it (the cache), so `cargo run` needs no setup.
        println!("cargo:rustc-link-arg=-Wl,-rpath,$ORIGIN:{}", dir.display());
    }
}
