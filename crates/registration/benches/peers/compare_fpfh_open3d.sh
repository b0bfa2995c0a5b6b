#!/usr/bin/env bash
# Issue 3 comparison: se3et's FPFH pipeline against Open3D 0.20's FPFH + RANSAC on the 15 redkitchen
# pairs of ../shared/data/3dmatch_test_samples/pairs.csv, each at identity and 8 seeded random src
# rotations (135 trials), success = RRE < 15 deg and RTE < 0.3 m.
#
# Run from the workspace root after
#   CARGO_TARGET_DIR=/root/.cache/se3et-target cargo build -p se3et --release --no-default-features
# Usage: crates/registration/benches/peers/compare_fpfh_open3d.sh [OUT_DIR] (default /tmp/se3et-fpfh-vs-open3d)
set -euo pipefail
OUT=${1:-/tmp/se3et-fpfh-vs-open3d}
SHARED=${SE3ET_SHARED:-../shared}
SAMPLES=$SHARED/data/3dmatch_test_samples
BIN=${SE3ET_BIN:-${CARGO_TARGET_DIR:-target}/release/se3et}
PYTHON=${SE3ET_OPEN3D_PYTHON:-/root/venv-o3d/bin/python}
mkdir -p "$OUT"
"$BIN" eval --pairs "$SAMPLES/pairs.csv" --fragments "$SAMPLES/fragments" --rotations 8 --output "$OUT/icp"
"$BIN" eval --pairs "$SAMPLES/pairs.csv" --fragments "$SAMPLES/fragments" --rotations 8 --no-icp --output "$OUT/noicp"
"$PYTHON" crates/registration/benches/peers/open3d_fpfh_pipeline.py "$OUT/icp/pairs.json" "$SAMPLES/fragments" "$OUT/icp" \
    --ours "se3et-no-icp=$OUT/noicp/pairs.json" | tee "$OUT/compare.md"
