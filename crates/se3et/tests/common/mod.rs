//! Helpers shared by the CLI tests: running the built binary and locating the demo data.

// Each test binary compiles this module separately and uses only part of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// The workspace root.
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A file of `data/demo/`.
pub fn demo(name: &str) -> PathBuf {
    workspace().join("data/demo").join(name)
}

/// Runs the `se3et` binary: (success, stdout, stderr).
pub fn se3et(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_se3et"))
        .args(args)
        .output()
        .expect("run se3et");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
