//! The `se3et info`, `convert` and `downsample` commands, run as the built binary.

use std::ffi::{OsStr, OsString};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use se3et_cloud::io;
use se3et_cloud::voxel::{VoxelMode, voxel_subsample};

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn demo_ref() -> PathBuf {
    workspace_root().join("data/demo/ref.npy")
}

fn malformed(name: &str) -> PathBuf {
    workspace_root()
        .join("crates/cloud/tests/data/malformed")
        .join(name)
}

fn se3et<S: AsRef<OsStr>>(args: &[S]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_se3et"))
        .args(args)
        .output()
        .unwrap()
}

macro_rules! run {
    ($($arg:expr),* $(,)?) => { se3et(&[$(OsString::from(&$arg)),*]) };
}

fn stdout(output: &Output) -> String {
    String::from_utf8(output.stdout.clone()).unwrap()
}

/// Asserts failure with exactly one `error: ...` line on stderr containing every `needle`, and no panic.
fn assert_one_line_error(output: &Output, needles: &[&str]) {
    assert!(
        !output.status.success(),
        "unexpectedly succeeded: {}",
        stdout(output)
    );
    let stderr = String::from_utf8(output.stderr.clone()).unwrap();
    assert!(!stderr.contains("panicked"), "{stderr}");
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "{stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    for needle in needles {
        assert!(
            lines[0].contains(needle),
            "`{needle}` missing from: {stderr}"
        );
    }
}

#[test]
fn info_prints_format_count_fields_and_bounds_of_the_demo_cloud() {
    let output = run!("info", demo_ref());
    assert!(output.status.success(), "{output:?}");
    let text = stdout(&output);
    assert!(
        text.contains("format:     NPY (binary (little endian))"),
        "{text}"
    );
    assert!(text.contains("points:     18977"), "{text}");
    assert!(text.contains("fields:     x y z"), "{text}");
    // The printed bounds are the library's bounds.
    let (lo, hi) = io::read(demo_ref()).unwrap().bounds().unwrap();
    for (k, axis) in ["x", "y", "z"].iter().enumerate() {
        let line = format!("{axis}:          min {:.6}  max {:.6}", lo[k], hi[k]);
        assert!(text.contains(&line), "`{line}` missing from {text}");
    }
}

#[test]
fn info_on_malformed_files_fails_with_one_line_naming_the_file_and_problem() {
    let path = malformed("ply_truncated_binary.ply");
    let output = run!("info", path);
    assert_one_line_error(
        &output,
        &[
            "ply_truncated_binary.ply",
            "truncated binary data: expected 100 vertices, found 41",
        ],
    );
    assert_one_line_error(
        &run!("info", malformed("npy_int_dtype.npy")),
        &["npy_int_dtype.npy", "<i4"],
    );
    assert_one_line_error(
        &run!("info", malformed("kitti_bad_length.bin")),
        &["multiple of 16"],
    );
    assert_one_line_error(&run!("info", "does/not/exist.ply"), &["does/not/exist.ply"]);
    assert_one_line_error(&run!("info", "cloud.las"), &["cloud.las", "extension"]);
}

#[test]
fn info_format_flag_overrides_the_extension() {
    let dir = tempfile::tempdir().unwrap();
    let odd = dir.path().join("cloud.dat");
    std::fs::copy(demo_ref(), &odd).unwrap();
    assert_one_line_error(&run!("info", odd), &["cloud.dat"]);
    let output = run!("info", odd, "--format", "npy");
    assert!(output.status.success(), "{output:?}");
    assert!(stdout(&output).contains("points:     18977"));
    assert!(!run!("info", odd, "--format", "las").status.success());
}

#[test]
fn convert_writes_every_format_that_reads_back_equal_to_the_input() {
    let dir = tempfile::tempdir().unwrap();
    let original = io::read(demo_ref()).unwrap();
    for (name, extra) in [
        ("a.ply", vec![]),
        ("b.ply", vec!["--encoding", "ascii"]),
        ("c.pcd", vec!["--encoding", "binary-compressed"]),
        ("d.xyz", vec![]),
        ("e.bin", vec![]),
        ("f.dat", vec!["--out-format", "pcd", "--encoding", "ascii"]),
    ] {
        let out = dir.path().join(name);
        let mut args: Vec<OsString> = vec!["convert".into(), demo_ref().into(), out.clone().into()];
        args.extend(extra.iter().map(OsString::from));
        let output = se3et(&args);
        assert!(output.status.success(), "{name}: {output:?}");
        assert!(stdout(&output).contains("wrote 18977 points"), "{name}");
        let format = if name == "f.dat" {
            Some(io::Format::Pcd)
        } else {
            None
        };
        let back = io::read_file(&out, format).unwrap().cloud;
        assert_eq!(back.points, original.points, "{name}");
    }
    // Converting back from PLY with an explicit input format.
    let ply_as_dat = dir.path().join("g.dat");
    std::fs::copy(dir.path().join("a.ply"), &ply_as_dat).unwrap();
    let npy = dir.path().join("g.npy");
    assert!(
        run!("convert", ply_as_dat, npy, "--in-format", "ply")
            .status
            .success()
    );
    assert_eq!(io::read(&npy).unwrap(), original);
}

#[test]
fn convert_refuses_bad_requests_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    assert_one_line_error(
        &run!("convert", demo_ref(), dir.path().join("out.las")),
        &["out.las", "--out-format"],
    );
    assert_one_line_error(
        &run!(
            "convert",
            demo_ref(),
            dir.path().join("out.xyz"),
            "--encoding",
            "binary"
        ),
        &["cannot write XYZ"],
    );
    assert_one_line_error(
        &run!(
            "convert",
            malformed("pcd_nan_ascii.pcd"),
            dir.path().join("o.ply")
        ),
        &["point 1"],
    );
    assert!(!dir.path().join("o.ply").exists());
}

#[test]
fn downsample_matches_the_library_voxel_filter_in_both_modes() {
    let dir = tempfile::tempdir().unwrap();
    let original = io::read(demo_ref()).unwrap();
    for (mode, voxel_mode) in [
        ("nearest", VoxelMode::NearestToCentroid),
        ("centroid", VoxelMode::Centroid),
    ] {
        let out = dir.path().join(format!("{mode}.ply"));
        let output = run!(
            "downsample",
            demo_ref(),
            out,
            "--voxel-size",
            "0.1",
            "--mode",
            mode
        );
        assert!(output.status.success(), "{output:?}");
        let got = io::read(&out).unwrap();
        let want = voxel_subsample(&original, 0.1, voxel_mode).unwrap();
        assert_eq!(got, want, "{mode}");
        assert!(
            got.len() < original.len() / 5 && !got.is_empty(),
            "{}",
            got.len()
        );
        assert!(stdout(&output).contains(&format!("18977 -> {} points", want.len())));
    }
}

#[test]
fn downsample_rejects_bad_voxel_sizes_and_inputs_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.ply");
    assert_one_line_error(
        &run!("downsample", demo_ref(), out, "--voxel-size", "0"),
        &["voxel size"],
    );
    assert_one_line_error(
        &run!("downsample", demo_ref(), out, "--voxel-size", "NaN"),
        &["voxel size"],
    );
    assert_one_line_error(
        &run!(
            "downsample",
            malformed("xyz_ragged_rows.xyz"),
            out,
            "--voxel-size",
            "0.1"
        ),
        &["line 3"],
    );
    assert!(!out.exists());
}
