#!/usr/bin/env bash
# The prepared device check: the test suite on Taichi's CUDA backend, then the loop at
# B = 1e3, 1e4, 1e5, the batched kernel solve at B = 1..4096 and the DeepONet forward pass beside
# the Taichi sweep (bench/device.py), into one JSON and one markdown table.
#
#   bench/device.sh [--arch cuda|cpu] [--out DIR]      (DIR default: $OUT, else bench/results/device)
#
# --arch cpu is the CI-sized dry run (tests/test_device_script.py runs it): a few tests and small
# batches, so the script cannot rot.  It installs nothing beyond the project's own set-up: it uses
# .venv, creating it with the Makefile's recipe if it is missing.  Budget on one GPU: the tests
# stop after TESTS_S seconds (default 270) and the measurements after BENCH_S (default 180), so
# the whole stays under 8 minutes; each stage's exit status is recorded, a failure does not stop
# the next stage.
set -u
cd "$(dirname "$0")/.."
ARCH=cuda
DEST="${OUT:-bench/results/device}"
while [ $# -gt 0 ]; do
    case "$1" in
        --arch) ARCH="$2"; shift 2 ;;
        --out) DEST="$2"; shift 2 ;;
        *) echo "usage: bench/device.sh [--arch cuda|cpu] [--out DIR]" >&2; exit 2 ;;
    esac
done
case "$ARCH" in cuda|cpu) ;; *) echo "--arch must be cuda or cpu" >&2; exit 2 ;; esac
mkdir -p "$DEST"
PY=.venv/bin/python
if [ ! -x "$PY" ]; then
    make -s .venv/.installed || { echo "no .venv and the project's set-up failed" >&2; exit 1; }
fi
echo "== device check: arch $ARCH, results in $DEST"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader

if [ "$ARCH" = cpu ]; then
    TESTS=(tests/test_basics.py)  # the dry run: the stage, not the suite
    DRY=(--dry-run)
    TESTS_S=${TESTS_S:-120}
    BENCH_S=${BENCH_S:-120}
else
    TESTS=()
    DRY=()
    TESTS_S=${TESTS_S:-270}
    BENCH_S=${BENCH_S:-180}
fi

echo "== tests on arch=$ARCH (at most ${TESTS_S} s)"
start=$(date +%s)
TISIM_ARCH=$ARCH timeout "$TESTS_S" "$PY" -m pytest -q -p no:cacheprovider ${TESTS[@]+"${TESTS[@]}"} \
    > "$DEST/tests.log" 2>&1
rc=$?
seconds=$(( $(date +%s) - start ))
tail -n 15 "$DEST/tests.log"
summary=$(grep -E "passed|failed|error" "$DEST/tests.log" | tail -n 1)
[ "$rc" = 124 ] && summary="stopped after ${TESTS_S} s: ${summary}"
"$PY" - "$DEST/tests.json" "$rc" "$seconds" "$summary" "TISIM_ARCH=$ARCH pytest -q ${TESTS[*]-}" <<'EOF'
import json, sys
path, rc, seconds, summary, command = sys.argv[1:]
json.dump({"rc": int(rc), "seconds": int(seconds), "summary": summary, "command": command.strip()}, open(path, "w"))
EOF

echo "== measurements on arch=$ARCH (at most ${BENCH_S} s)"
timeout "$BENCH_S" "$PY" bench/device.py --arch "$ARCH" --out "$DEST" --tests-json "$DEST/tests.json" \
    ${DRY[@]+"${DRY[@]}"} > "$DEST/bench.log" 2>&1
bench_rc=$?
cat "$DEST/bench.log" | grep -v "^\[Taichi\]" | tail -n 60
echo "== done: tests exit $rc, measurements exit $bench_rc; $DEST/device.json, $DEST/device.md"
[ "$rc" = 0 ] && [ "$bench_rc" = 0 ]
