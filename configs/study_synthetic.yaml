# The synthetic benchmark study (benchmarks/study_synthetic.py): every ablation row is trained with
# these settings, only model.preset changes. A narrow network (the paper's architecture with fewer
# channels), no dropout and precise BN, so that short CPU runs learn something; see
# docs/results-synthetic.md for what that does and does not say about the paper.
name: study_synthetic
seed: 1677330429
model:
  preset: D0
  encoder_channels: [32, 32, 64, 64, 128]
  head_hidden: [128, 64, 64]
  head_dropout: 0.0
data: {root: runs/study/data, sources: [Real], workers: 1}
train:
  steps: 300
  batch_size: 8
  out_dir: runs/study/train
  checkpoint_every: 100
  log_every: 10
  threads: 2
  tensorboard: false
  precise_bn_batches: 10
optim: {lr: 0.001, warmup_steps: 20}
eval: {split: real_test, detections: runs/study/data/segmentation_results, seed: 1677483078}
