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

/// Runs `se3et register` on the demo pair with `--method se3et` and `extra` flags.
pub fn register_demo_se3et(extra: &[&str]) -> (bool, String, String) {
    let (ref_, src) = (demo("ref.npy"), demo("src.npy"));
    let mut args = vec![
        "register",
        ref_.to_str().unwrap(),
        src.to_str().unwrap(),
        "--method",
        "se3et",
    ];
    args.extend_from_slice(extra);
    se3et(&args)
}
