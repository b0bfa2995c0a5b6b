#!/usr/bin/env bash
# One same-run comparison on the demo pair: the official SE3ET-I forward (the peer that
# ../shared/tools/official_peer builds), our forward in the profile bench, and `se3et register`
# per method with the shipped model (3 one-shot runs each). Run from the repository root with
# nothing else running:
#   OFFICIAL_TIMER="/tmp/official/venv/bin/python /tmp/official/time_se3et.py" \
#     bash crates/model/benches/peers/same_run.sh
set -euo pipefail
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/se3et-ci-target}"
cargo build -q --release -p se3et --bin se3et
cargo bench -q -p se3et-model --bench profile --no-run
bin="$CARGO_TARGET_DIR/release/se3et"
if [[ -n "${OFFICIAL_TIMER:-}" ]]; then
  echo "== official SE3ET-I forward"
  $OFFICIAL_TIMER --runs 2 2>&1 | grep summary
else
  echo "== official SE3ET-I forward: not run (set OFFICIAL_TIMER, see ../shared/tools/official_peer)"
fi
echo "== ours: profile bench"
cargo bench -q -p se3et-model --bench profile -- --runs 3 --depth 1 2>&1 | grep -v "Finished\|Running"
echo "== se3et register, total ms per pair"
json="$(mktemp)"
for method in fpfh se3et auto "se3et --config configs/se3et_i_3dmatch.toml --random-init --seed 1"; do
  for _ in 1 2 3; do
    # shellcheck disable=SC2086
    "$bin" register data/demo/ref.npy data/demo/src.npy --method $method \
      --gt data/demo/ref_from_src.txt --json "$json" > /dev/null 2>&1
    python3 -c "import json, sys; d = json.load(open(sys.argv[1])); \
print('%-70s %6.0f ms  RRE %.2f deg' % (sys.argv[2], d['timings_ms']['total'], d['rre_deg']))" "$json" "$method"
  done
done
rm -f "$json"
