#!/usr/bin/env bash
# GPU convergence check (issue 13, item 5): the full D0 on a 2,000-frame synthetic set, ~6 minutes
# of training on one GPU, then the NOCS evaluation on the held-out synthetic test split (its
# detections, 3 evaluation seeds). Writes runs/gpu_convergence/{data,train,eval} and a summary with
# the card's name in runs/gpu_convergence/summary.txt, to be copied into docs/results-synthetic.md.
#
#   bash benchmarks/gpu_convergence.sh            # from the repository root, with .venv set up
#
# Status: prepared, NOT yet run on a GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/gpu_convergence}
WORKERS=${WORKERS:-$(nproc)}
CONFIG=configs/gpu_convergence.yaml
mkdir -p "$OUT"
SUMMARY="$OUT/summary.txt"
stamp() { date -u +%H:%M:%S; }
{
  echo "gpu_convergence.sh $(git rev-parse --short HEAD 2>/dev/null || echo unknown) $(date -u +%F)"
  $PY -c "import torch; print('device:', torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'NO CUDA')"
} | tee "$SUMMARY"
$PY -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device: this script trains on a GPU')"

echo "[$(stamp)] synth: 2000 train + 200 test frames" | tee -a "$SUMMARY"
start=$SECONDS
$PY -m hspose.cli synth --out "$OUT/data" --train-frames 2000 --test-frames 200 --seed 3 \
  --workers "$WORKERS" --frames-per-scene 5
$PY -m hspose.cli prepare --root "$OUT/data" --workers "$WORKERS"
echo "[$(stamp)] data ready in $((SECONDS - start)) s" | tee -a "$SUMMARY"

start=$SECONDS
$PY -m hspose.cli train "$CONFIG" --set data.root="$OUT/data" --set train.out_dir="$OUT/train" \
  --set eval.detections="$OUT/data/segmentation_results" --set data.workers="$WORKERS" --resume
echo "[$(stamp)] training took $((SECONDS - start)) s" | tee -a "$SUMMARY"
tail -n 3 "$OUT/train/learning_curve.jsonl" | tee -a "$SUMMARY"

start=$SECONDS
last=$(ls "$OUT"/train/checkpoints/step_*.pt | sort | tail -n 1)
$PY -m hspose.cli evaluate "$CONFIG" --checkpoint "$OUT/train/checkpoints/step_0000000.pt" --label untrained \
  --checkpoint "$last" --label trained --seeds 3 --device cuda --out "$OUT/eval" \
  --set data.root="$OUT/data" --set eval.detections="$OUT/data/segmentation_results"
echo "[$(stamp)] evaluation took $((SECONDS - start)) s; report: $OUT/eval/report.md" | tee -a "$SUMMARY"
