# benchmarks/gpu_convergence.sh: the full D0 (paper widths, 1028 points, dropout 0.2) on a
# 2,000-frame synthetic set, about 6 minutes of training on one GPU, then the NOCS evaluation.
# The optimiser is the short-budget one of configs/synthetic_demo.yaml (RAdam beta2 0.99, no
# gradient centralisation, lr 1e-3 with a 100-step warm-up; the reasons are written there), batch
# 32 as the paper. steps: sized for ~6 minutes at an assumed ~20 steps/s on an H100; NOT YET RUN
# on any GPU, so adjust train.steps once the first run has printed its speed.
name: gpu_convergence
seed: 1677330429
model: {preset: D0}
data: {root: runs/gpu_convergence/data, sources: [Real], workers: 8}
train:
  steps: 7000
  batch_size: 32
  out_dir: runs/gpu_convergence/train
  checkpoint_every: 1000
  log_every: 50
  device: cuda
  tensorboard: true
  precise_bn_batches: 50
optim: {lr: 0.001, warmup_steps: 100, betas: [0.95, 0.99], gradient_centralization: false}
eval: {split: real_test, detections: runs/gpu_convergence/data/segmentation_results, seed: 1677483078,
       curve_every: 500, curve_samples: 128}
