#!/usr/bin/env bash
# The GPU check (issue 13, part 4): about 5 minutes on one H100 / H200, 10 at most (every step has a time limit).
#
#   benchmarks/gpu_check.sh [--cpu-dry-run] [--out DIR]
#
#   a) the suite's CUDA-marked tests: `pytest -m gpu tests/` (tests/test_cuda.py: fp16 + GradScaler training and
#      resume, checked-bf16 extraction against fp32, CUDA fp32 extraction against the CPU, SyncBatchNorm under
#      2-process NCCL when there are 2 GPUs (else skipped, with the reason in the results); tests/test_mise.py)
#   b) training it/s of `onet` and `paper+attn12` at batch 64 (2,048 points, 224 px), fp32: the model step on
#      resident tensors and `aonet train` on a synthetic set with its DataLoader; bf16 model steps beside them.
#      Goal: >= 20 it/s for onet on an H100.
#   c) extraction seconds per mesh (MISE 32 -> 128 + marching cubes, full-size model): goal <= 0.1 s
#   d) evaluation per mesh: CPU only (aonet.geometry.nearest_neighbours is pykdtree; there is no CUDA path)
#
# Data: `aonet build-data --synthetic` (4 categories x 24 shapes at ONet's sizes) into a temporary folder.
# Writes DIR/gpu_check_results.md (the tables), DIR/<step>.log and DIR/rows_*.json; DIR defaults to $OUT when set
# (the device tool's output folder), else ${TMPDIR:-/tmp}/aonet-gpu-check. Exit code: 0 when every step passed
# (or when there is no CUDA: then it says "not run"), 1 when a step failed or timed out.
#
# --cpu-dry-run runs every step on the CPU at tiny sizes (tiny preset, a few steps, MISE 16 -> 32) to prove the
# script itself; its numbers are not GPU numbers and no goal is checked. Python: $PYTHON, else .venv/bin/python,
# else python3.
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."
REPO=$PWD
PY=${PYTHON:-}
if [[ -z $PY ]]; then
    if [[ -x .venv/bin/python ]]; then PY=$REPO/.venv/bin/python; else PY=python3; fi
fi
export PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}"

DRY=0
OUTDIR=${OUT:-${TMPDIR:-/tmp}/aonet-gpu-check}
while (($#)); do
    case $1 in
        --cpu-dry-run) DRY=1 ;;
        --out) OUTDIR=${2:?--out needs a folder}; shift ;;
        -h | --help) sed -n '2,22p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "gpu_check.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done
mkdir -p "$OUTDIR"
rm -f "$OUTDIR"/rows_*.json "$OUTDIR"/*.log
RESULTS=$OUTDIR/gpu_check_results.md
WORK=$(mktemp -d "${TMPDIR:-/tmp}/aonet-gpu-check-work.XXXXXX")
trap 'rm -rf "$WORK"' EXIT

# ------------------------------------------------------------------------------------------- the machine
"$PY" - > "$OUTDIR/machine.txt" <<'EOF'
import platform, subprocess, torch
print(f"torch {torch.__version__}, CUDA build {torch.version.cuda}, Python {platform.python_version()}")
print(f"cuda available: {torch.cuda.is_available()}, devices: {torch.cuda.device_count()}")
for i in range(torch.cuda.device_count()):
    p = torch.cuda.get_device_properties(i)
    print(f"  cuda:{i} {p.name}, {p.total_memory / 2**30:.0f} GiB, bf16 {torch.cuda.is_bf16_supported()}")
try:
    out = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                         capture_output=True, text=True, timeout=20).stdout.strip()
    print(f"driver {out.splitlines()[0]}" if out else "driver: nvidia-smi printed nothing")
except (OSError, subprocess.SubprocessError):
    print("driver: no nvidia-smi")
EOF
CUDA=$("$PY" -c 'import torch; print(int(torch.cuda.is_available()))')
COMMIT=$(git -C "$REPO" rev-parse --short HEAD 2>/dev/null || echo unknown)
CPUS=$(nproc)
echo "aonet GPU check, commit $COMMIT, $(date -u '+%Y-%m-%d %H:%M UTC'), $CPUS CPUs"
cat "$OUTDIR/machine.txt"

if [[ $CUDA != 1 && $DRY != 1 ]]; then
    msg="GPU check: not run (torch.cuda.is_available() is False on this machine; --cpu-dry-run proves the script)"
    echo "$msg"
    { echo "# aonet GPU check: not run"; echo; echo "$msg"; echo; echo "commit $COMMIT, $(date -u '+%Y-%m-%d %H:%M UTC')"
      echo; sed 's/^/    /' "$OUTDIR/machine.txt"; } > "$RESULTS"
    echo "results: $RESULTS"
    exit 0
fi

if [[ $DRY == 1 ]]; then
    MODE="CPU dry run (tiny sizes; not GPU numbers, no goal checked)"
    DEV=cpu
    DATA_ARGS=(--categories chair,table --shapes-per-category 4 --views 2 --img-size 64 --points 5000
        --surface-points 2000 --workers 1)
    PRESETS=(tiny tiny+attn12)
    TRAIN_ARGS=(--batch 4 --steps 3 --warmup 1 --workers 0)
    ONET_GOAL=0
    EXTRACT_ARGS=(--preset tiny --reps 1 --resolution0 16 --upsampling-steps 1 --goal 0)
    LIMIT_TESTS=240 LIMIT_DATA=120 LIMIT_TRAIN=240 LIMIT_EXTRACT=120
else
    MODE="CUDA"
    DEV=cuda
    DATA_ARGS=(--categories chair,table,car,airplane --shapes-per-category 24 --workers "$CPUS")
    PRESETS=(onet paper+attn12)
    WORKERS=$((CPUS > 4 ? (CPUS - 2 > 12 ? 12 : CPUS - 2) : 2))
    TRAIN_ARGS=(--batch 64 --steps 60 --warmup 10 --workers "$WORKERS")
    ONET_GOAL=20
    EXTRACT_ARGS=(--preset onet --reps 5 --goal 0.1)
    LIMIT_TESTS=180 LIMIT_DATA=60 LIMIT_TRAIN=75 LIMIT_EXTRACT=75
fi
echo "mode: $MODE; output: $OUTDIR"

# ------------------------------------------------------------------------------------------- steps
STEPS=()
FAILED=0
step() { # step NAME LIMIT_S COMMAND...: run with a time limit, log to OUTDIR/NAME.log, record the outcome
    local name=$1 limit=$2 rc=0 t0=$SECONDS word
    shift 2
    echo "== $name (limit ${limit} s)"
    timeout --kill-after=15 "$limit" "$@" > "$OUTDIR/$name.log" 2>&1 || rc=$?
    tail -n 8 "$OUTDIR/$name.log" | sed 's/^/   /'
    case $rc in
        0) word=passed ;;
        124 | 137) word="**timed out** (${limit} s)" ;;
        *) word="**failed** (exit $rc)" ;;
    esac
    ((rc == 0)) || FAILED=$((FAILED + 1))
    STEPS+=("| $name | $word | $((SECONDS - t0)) s | $name.log |")
}

# a) CUDA-marked tests (all of tests/, so gpu tests added anywhere are run; -rs lists every skip with its reason)
step cuda_tests "$LIMIT_TESTS" "$PY" -m pytest -m gpu -rs -q -p no:cacheprovider tests/

# synthetic data
DATA=$WORK/data
step build_data "$LIMIT_DATA" "$PY" -m aonet build-data --synthetic --out "$DATA" "${DATA_ARGS[@]}" --no-progress

# b) training it/s: fp32 model step + `aonet train` on the data, then bf16 model step
for preset in "${PRESETS[@]}"; do
    goal=0
    [[ $preset == onet ]] && goal=$ONET_GOAL
    tag=${preset//+/_}
    step "train_${tag}_fp32" "$LIMIT_TRAIN" "$PY" benchmarks/gpu_speed.py train --preset "$preset" --device "$DEV" \
        --amp none --data "$DATA" "${TRAIN_ARGS[@]}" --goal "$goal" --json "$OUTDIR/rows_1_train.json"
    step "train_${tag}_bf16" "$LIMIT_TRAIN" "$PY" benchmarks/gpu_speed.py train --preset "$preset" --device "$DEV" \
        --amp bf16 "${TRAIN_ARGS[@]}" --goal "$goal" --json "$OUTDIR/rows_1_train.json"
done

# c) extraction per mesh and photo -> mesh
step extract "$LIMIT_EXTRACT" "$PY" benchmarks/gpu_speed.py extract --device "$DEV" --data "$DATA" \
    "${EXTRACT_ARGS[@]}" --json "$OUTDIR/rows_2_extract.json"

# d) evaluation: no CUDA path to time
EVAL_NOTE="evaluation per mesh: CPU only (aonet.geometry.nearest_neighbours uses pykdtree; no CUDA nearest-neighbour \
path exists, so there is nothing to time on the GPU; CPU numbers: benchmarks/eval_speed.py)"
echo "== eval: $EVAL_NOTE"

# ------------------------------------------------------------------------------------------- results
SPEED=$("$PY" benchmarks/gpu_speed.py table "$OUTDIR" 2> /dev/null || echo "(no speed rows: see the logs)")
TESTS=$(grep -E '(passed|failed|skipped|error|deselected)' "$OUTDIR/cuda_tests.log" | tail -n 1 || true)
SKIPS=$(grep -E '^SKIPPED' "$OUTDIR/cuda_tests.log" || true)
{
    echo "# aonet GPU check: $MODE"
    echo
    echo "commit $COMMIT, $(date -u '+%Y-%m-%d %H:%M UTC'), $CPUS CPUs, $SECONDS s in all"
    echo
    sed 's/^/    /' "$OUTDIR/machine.txt"
    echo
    echo "| step | outcome | time | log |"
    echo "|---|---|---:|---|"
    printf '%s\n' "${STEPS[@]}"
    echo
    echo "CUDA-marked tests: ${TESTS:-no summary line (see cuda_tests.log)}"
    if [[ -n $SKIPS ]]; then
        echo
        echo "Skipped, with the reason:"
        echo
        echo "$SKIPS" | sed 's/^/    /'
    fi
    echo
    echo "$SPEED"
    echo
    echo "$EVAL_NOTE"
} > "$RESULTS"
echo
cat "$RESULTS"
echo
echo "results: $RESULTS ($SECONDS s)"
if ((FAILED > 0)); then
    echo "gpu_check.sh: $FAILED step(s) failed or timed out" >&2
    exit 1
fi
