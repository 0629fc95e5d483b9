//! Helpers shared by the integration tests.
#![allow(dead_code)]

#[macro_use]
pub mod pg;
pub mod tiny_weights;

use std::path::PathBuf;

/// The `../shared` folder (fixtures and real data) beside the repository, or `MSG_SHARED_DIR`.
/// Tests that need it call this and return early, printing why, when it is absent; `.ci/run`
/// sets `MSG_REQUIRE_SHARED=1` so that a missing folder fails CI instead of skipping.
pub fn shared_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("MSG_SHARED_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared"));
    if dir.join("fixtures").is_dir() {
        return Some(dir);
    }
    if std::env::var_os("MSG_REQUIRE_SHARED").is_some() {
        panic!("MSG_REQUIRE_SHARED is set but {} has no fixtures/", dir.display());
    }
    eprintln!("skipping: needs ../shared (fixtures and data), not found at {}", dir.display());
    None
}

/// Returns early from a test when `../shared` is not available.
#[macro_export]
macro_rules! require_shared {
    () => {
        match common::shared_dir() {
            Some(d) => d,
            None => return,
        }
    };
}
