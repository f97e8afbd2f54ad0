# The `make demo` run: a narrow HS-Pose (the D0 architecture with fewer channels) trained on the
# synthetic set for a few CPU minutes. It shows the pipeline working end to end and the pose error
# falling; it is not meant to reach the paper's accuracy (see docs/results-synthetic.md).
name: synthetic_demo
seed: 1677330429
model:
  preset: D0
  encoder_channels: [32, 32, 64, 64, 128]
  head_hidden: [128, 64, 64]
  head_dropout: 0.0
data: {root: runs/demo/data, sources: [Real], workers: 1}
train:
  steps: 300
  batch_size: 8
  out_dir: runs/demo/train
  checkpoint_every: 50
  log_every: 10
  threads: 2
  tensorboard: true
  precise_bn_batches: 10
optim: {lr: 0.001, warmup_steps: 20}
eval: {split: real_test, detections: runs/demo/data/segmentation_results, seed: 1677483078}
