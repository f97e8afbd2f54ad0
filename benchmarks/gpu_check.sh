#!/usr/bin/env bash
# One prepared GPU check, under 8 minutes on one GPU (every step has its own time limit):
#   1. tests/test_cuda.py (GPU forward = CPU forward, training kernels on the GPU, a bf16 step);
#   2. D0 training steps/s at batch 16, fp32 and bf16 (autocast), against the official-cost step;
#   3. inference objects/s at batch 1 and 32 against the official forward under no_grad;
#   4. benchmarks/gpu_modes.py: eager, compiled (torch.compile) and CUDA-graph-replayed inference at
#      batch 1 and 32; training steps/s at batch 16 in fp32 and bf16 against the official code's own
#      step when OFFICIAL_REPO names a checkout of it; CUDA kernels launched per call (torch.profiler);
#   5. a D0 training step and an inference forward under torch.cuda.set_sync_debug_mode("error")
#      (benchmarks/sync_check.py: any host synchronisation is an error), fp32 and bf16.
# The limits add up to under 8 minutes. This script has not yet run on a GPU.
# Timings are synchronised (torch.cuda.synchronize around each timed call) and interleaved.
#
#     bash benchmarks/gpu_check.sh            # writes runs/gpu_check/*.txt and *.json
#     OFFICIAL_REPO=path/to/HS-Pose bash benchmarks/gpu_check.sh
#
# PYTHON picks the interpreter (default: .venv/bin/python if present, else python); OUT the folder.
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ -z "${PYTHON:-}" ]]; then
    if [[ -x .venv/bin/python ]]; then PYTHON=.venv/bin/python; else PYTHON=python; fi
fi
OUT="${OUT:-runs/gpu_check}"
mkdir -p "$OUT"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}" OMP_WAIT_POLICY=PASSIVE
status=0

step() {  # step NAME SECONDS COMMAND...: run with a time limit, log to $OUT/NAME.txt, keep going on failure
    local name=$1 limit=$2
    shift 2
    echo "== $name (limit ${limit}s): $*"
    if ! timeout "$limit" "$@" 2>&1 | tee "$OUT/$name.txt"; then
        echo "!! $name failed or ran out of time (see $OUT/$name.txt)"
        status=1
    fi
}

"$PYTHON" - <<'PY' | tee "$OUT/device.txt"
import torch
assert torch.cuda.is_available(), "no CUDA device visible to torch"
p = torch.cuda.get_device_properties(0)
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, {p.name}, {p.total_memory / 2**30:.0f} GiB")
PY

step test_cuda 75 "$PYTHON" -m pytest tests/test_cuda.py -q -p no:cacheprovider
step train_fp32 70 "$PYTHON" benchmarks/bench_train.py --device cuda --presets D0 --batch 16 --rounds 5 \
    --dtype float32 ${OFFICIAL_REPO:+--official-repo "$OFFICIAL_REPO"} --json "$OUT/train_fp32.json"
step train_bf16 70 "$PYTHON" benchmarks/bench_train.py --device cuda --presets D0 --batch 16 --rounds 5 \
    --dtype bfloat16 ${OFFICIAL_REPO:+--official-repo "$OFFICIAL_REPO"} --json "$OUT/train_bf16.json"
step inference 70 "$PYTHON" benchmarks/bench_inference.py --device cuda --presets D0 --batches 1 32 --rounds 5 \
    ${OFFICIAL_REPO:+--official-repo "$OFFICIAL_REPO"} --json "$OUT/inference.json"
# Eager, compiled and CUDA-graph-replayed inference at batch 1 and 32; training steps/s in fp32 and
# bf16 against the official code's step (OFFICIAL_REPO: a checkout of it); kernels per call.
step gpu_modes 140 "$PYTHON" benchmarks/gpu_modes.py --device cuda --preset D0 --batches 1 32 --train-batch 16 \
    ${OFFICIAL_REPO:+--official-repo "$OFFICIAL_REPO"} --json "$OUT/gpu_modes.json"
step sync_check 45 "$PYTHON" benchmarks/sync_check.py --device cuda --batch 16 --dtypes float32 bfloat16
exit $status
