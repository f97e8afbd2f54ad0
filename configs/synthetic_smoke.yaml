# A tiny run on synthetic data for CPU: checks the whole loop in about a minute.
name: synthetic_smoke
seed: 1677330429
model: {preset: D0}
data: {root: data/synthetic, sources: [Real], workers: 1}
train: {steps: 20, batch_size: 4, out_dir: runs/synthetic_smoke, checkpoint_every: 10, log_every: 5, tensorboard: false}
optim: {warmup_steps: 5}
eval: {split: real_test, detections: data/synthetic/segmentation_results, max_frames: 10}
