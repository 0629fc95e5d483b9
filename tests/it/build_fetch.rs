//! `build/fetch_wheel.py`, which build.rs runs to fetch MKL and oneDNN from PyPI, against a
//! package index served on loopback: it keeps only the named files of a wheel whose bytes
//! match the pinned sha256, and leaves nothing behind when the index, the wheel or the pin
//! disagree (a half-fetched library would otherwise be linked by the next build); and the
//! binary it links finds the library beside itself first.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

const WHEEL: &str = "demo_pkg-1.0-py2.py3-none-manylinux1_x86_64.whl";
const LIBRARY: &[u8] = b"\x7fELF not really a library";

/// `python3 -m http.server` on a free loopback port, killed on drop.
struct Index {
    child: Child,
    url: String,
}

impl Drop for Index {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(root: &Path) -> Index {
    let mut child = Command::new("python3")
        .args(["-u", "-m", "http.server", "0", "--bind", "127.0.0.1", "--directory"])
        .arg(root)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("python3 runs (build.rs needs it to fetch MKL and oneDNN)");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    // "Serving HTTP on 127.0.0.1 port 40123 (http://127.0.0.1:40123/) ..."
    let port = line.split(" port ").nth(1).and_then(|r| r.split_whitespace().next()).expect(&line).to_string();
    Index { child, url: format!("http://127.0.0.1:{port}") }
}

/// A wheel holding the library, a second copy under another name and a licence, listed in
/// `pypi/demo-pkg/json` with a relative link (as mirrors give) and `listed_sha`.
fn make_index(root: &Path, listed_sha: Option<&str>) -> String {
    let files = root.join("files");
    std::fs::create_dir_all(&files).unwrap();
    let wheel = files.join(WHEEL);
    let script = "import sys, zipfile\n\
                  with zipfile.ZipFile(sys.argv[1], 'w', zipfile.ZIP_DEFLATED) as z:\n\
                  \x20   z.writestr('demo_pkg-1.0.data/data/lib/libdemo.so.1', sys.argv[2])\n\
                  \x20   z.writestr('demo_pkg-1.0.data/data/lib/libdemo.so', sys.argv[2])\n\
                  \x20   z.writestr('demo_pkg-1.0.dist-info/LICENSE.txt', 'licence')\n";
    let status = Command::new("python3")
        .args(["-c", script])
        .arg(&wheel)
        .arg(std::str::from_utf8(LIBRARY).unwrap())
        .status()
        .unwrap();
    assert!(status.success());
    let bytes = std::fs::read(&wheel).unwrap();
    let sha = sha256_hex(&wheel);
    let listing = serde_json::json!({"releases": {"1.0": [
        {"filename": "demo_pkg-1.0.tar.gz", "url": "../../files/demo_pkg-1.0.tar.gz", "size": 1,
         "digests": {"sha256": "00"}},
        {"filename": WHEEL, "url": format!("../../files/{WHEEL}"), "size": bytes.len(),
         "digests": {"sha256": listed_sha.unwrap_or(&sha)}},
    ]}});
    std::fs::create_dir_all(root.join("pypi/demo-pkg")).unwrap();
    std::fs::write(root.join("pypi/demo-pkg/json"), listing.to_string()).unwrap();
    sha
}

fn sha256_hex(path: &Path) -> String {
    let out = Command::new("python3")
        .args(["-c", "import hashlib, sys; print(hashlib.sha256(open(sys.argv[1], 'rb').read()).hexdigest())"])
        .arg(path)
        .output()
        .unwrap();
    String::from_utf8(out.stdout).unwrap().trim().to_string()
}

fn fetch(index: &Index, pinned: &str, dest: &Path, files: &[&str]) -> std::process::Output {
    Command::new("python3")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("build/fetch_wheel.py"))
        .args(["demo-pkg", "1.0", pinned])
        .arg(dest)
        .arg(&index.url)
        .args(files)
        .output()
        .unwrap()
}

/// What is in the cache's parent: the destination, if it appeared, and no temporary folder.
fn leftovers(parent: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(parent).unwrap().map(|e| e.unwrap().path()).collect()
}

#[test]
fn keeps_only_the_named_files_of_the_pinned_wheel() {
    let dir = tempfile::tempdir().unwrap();
    let sha = make_index(&dir.path().join("index"), None);
    let index = serve(&dir.path().join("index"));
    let cache = dir.path().join("cache");
    let dest = cache.join("1.0");
    let out = fetch(&index, &sha.to_uppercase(), &dest, &["libdemo.so.1"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(std::fs::read(dest.join("lib/libdemo.so.1")).unwrap(), LIBRARY);
    let kept: Vec<_> = std::fs::read_dir(dest.join("lib")).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(kept, ["libdemo.so.1"]);
    let source = std::fs::read_to_string(dest.join("SOURCE")).unwrap();
    assert_eq!(source, format!("{WHEEL} sha256 {sha}\n"));
    assert_eq!(leftovers(&cache), std::slice::from_ref(&dest));
    // A second fetch into a finished cache (another build won the race) keeps that copy.
    let again = fetch(&index, &sha, &dest, &["libdemo.so.1"]);
    assert!(again.status.success(), "{}", String::from_utf8_lossy(&again.stderr));
    assert_eq!(leftovers(&cache), [dest]);
}

#[test]
fn refuses_a_wheel_other_than_the_pinned_one() {
    let cases: [(&str, Option<&str>, &str, &str); 3] = [
        // The index lists another wheel than build.rs pins (a new upload, or another index).
        ("listed", None, "pinned", "build.rs pins"),
        // The index lists the pin, but the bytes served are another wheel's.
        ("served", Some("pinned"), "pinned", "expected"),
        // The pinned wheel lacks a file build.rs needs.
        ("missing", None, "own", "has no libdemo.so.9"),
    ];
    for (what, listed, pinned, says) in cases {
        let dir = tempfile::tempdir().unwrap();
        let other = "ab".repeat(32);
        let listed = listed.map(|_| other.as_str());
        let own = make_index(&dir.path().join("index"), listed);
        let index = serve(&dir.path().join("index"));
        let pinned = if pinned == "own" { own.as_str() } else { other.as_str() };
        let cache = dir.path().join("cache");
        let dest = cache.join("1.0");
        let files: &[&str] = if what == "missing" { &["libdemo.so.1", "libdemo.so.9"] } else { &["libdemo.so.1"] };
        let out = fetch(&index, pinned, &dest, files);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{what}: {stderr}");
        assert!(stderr.contains(says), "{what}: {stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "{what}: one line says why: {stderr}");
        assert!(!dest.exists(), "{what}: nothing half-fetched");
        if cache.exists() {
            assert!(leftovers(&cache).is_empty(), "{what}: {:?}", leftovers(&cache));
        }
    }
}

/// The rpath build.rs gives a binary linked against a fetched oneDNN names its own folder
/// first: a binary moved elsewhere with `libdnnl.so.3` beside it loads that copy (and runs),
/// which is how the Docker image and any other deployment ship it.
#[test]
fn a_moved_binary_loads_the_library_beside_it() {
    let bin = Path::new(env!("CARGO_BIN_EXE_msg-server"));
    let ldd = |path: &Path| String::from_utf8(Command::new("ldd").arg(path).output().unwrap().stdout).unwrap();
    let linked = ldd(bin);
    let Some(lib) = linked.lines().find_map(|l| {
        let path = l.split("=>").nth(1)?.split_whitespace().next()?;
        l.contains("libdnnl.so").then(|| PathBuf::from(path))
    }) else {
        let version = msg_server::model::kernels::gemm::onednn_version();
        assert!(version.is_none(), "oneDNN {version:?} is linked but ldd lists none:\n{linked}");
        eprintln!("build_fetch: this build has no oneDNN, so no rpath to check");
        return;
    };
    if lib.starts_with("/usr/lib") || lib.starts_with("/lib") {
        eprintln!("build_fetch: the system's oneDNN ({}) needs no rpath", lib.display());
        return;
    }
    let dir = tempfile::tempdir_in(env!("CARGO_TARGET_TMPDIR")).unwrap();
    let moved = dir.path().join("msg-server");
    std::fs::hard_link(bin, &moved).or_else(|_| std::fs::copy(bin, &moved).map(|_| ())).unwrap();
    let beside = dir.path().join(lib.file_name().unwrap());
    std::fs::copy(&lib, &beside).unwrap();
    let found = ldd(&moved);
    assert!(found.contains(&format!("=> {}", beside.display())), "{found}");
    let out = Command::new(&moved).arg("--version").output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}
