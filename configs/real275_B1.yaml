# REAL275, paper ablation row B1, with the official training recipe (docs/design.md §4):
# REAL275 train only, batch 16 × 1500 steps × 150 "epochs" = 225k iterations, Ranger lr 1e-4,
# 1000-step warm-up, flat, cosine over the last 28 %, gradient clipping at 5.
# Several GPUs: torchrun --nproc_per_node=N -m hspose.cli train configs/real275_B1.yaml
#   (batch_size is per process: use --set train.batch_size=$((16 / N)) to keep the global batch).
name: real275_B1
seed: 1677330429
model: {preset: B1}
data: {root: data/NOCS, sources: [Real], workers: 8}
train: {steps: 225000, batch_size: 16, out_dir: runs/real275_B1, checkpoint_every: 15000, log_every: 50}
optim: {lr: 0.0001, warmup_steps: 1000}
eval: {split: real_test, detections: data/segmentation_results, seed: 1677483078}
