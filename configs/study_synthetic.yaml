# The synthetic benchmark study (benchmarks/study_synthetic.py): every row (ablation preset, or D0
# with RF-F = ORL = k) is trained with these settings and the same number of steps; only the model
# section changes. A narrow network (the paper's architecture with fewer channels), no dropout and
# precise BN, and the short-budget optimiser settings of configs/synthetic_demo.yaml (RAdam beta2
# 0.99, no gradient centralisation; the reasons are written there), so that every row learns
# orientation within a CPU budget. See docs/results-synthetic.md for what that does and does not
# say about the paper.
# data.num_points 512 (paper 1028), as the demo: half the cost per step, so that the rows at 1,500
# steps fit the study's two-hour budget on 2 cores.
name: study_synthetic
seed: 1677330429
model:
  preset: D0
  encoder_channels: [32, 32, 64, 64, 128]
  head_hidden: [128, 64, 64]
  head_dropout: 0.0
data: {root: runs/study/data, sources: [Real], workers: 1, num_points: 512}
train:
  steps: 1500
  batch_size: 8
  out_dir: runs/study/train
  checkpoint_every: 250
  log_every: 25
  threads: 2
  tensorboard: false
  precise_bn_batches: 20
optim: {lr: 0.001, warmup_steps: 50, betas: [0.95, 0.99], gradient_centralization: false}
eval: {split: real_test, detections: runs/study/data/segmentation_results, seed: 1677483078}
