# CAMERA25: synthetic CAMERA train split only, evaluated on CAMERA val with its detections.
# The CAMERA mean-size table (docs/design.md §3.2); the paper trains 300 epochs on CAMERA25.
name: camera25_D0
seed: 1677330429
model: {preset: D0, mean_size_source: camera}
data: {root: data/NOCS, sources: [CAMERA], workers: 8, mean_size_source: camera}
train: {steps: 450000, batch_size: 16, out_dir: runs/camera25_D0, checkpoint_every: 15000, log_every: 50}
optim: {lr: 0.0001, warmup_steps: 1000}
eval: {split: camera_val, detections: data/segmentation_results, seed: 1678917637}
