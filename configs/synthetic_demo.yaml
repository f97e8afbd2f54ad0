# The `make demo` run: a narrow HS-Pose (the D0 architecture with fewer channels) trained on the
# synthetic set within a CPU budget (2 cores, <= 20 minutes including set-up), so that it shows
# orientation learned; it is not meant to reach the paper's accuracy (docs/results-synthetic.md).
#
# A short-budget recipe, not the paper's (configs/real275_*.yaml keep the official one). Each
# change has a measured reason (benchmarks/study_synthetic.py, issue 13, README "Demo"):
# - optim.betas [0.95, 0.99]: RAdam's variance rectifier scales every step by r_t, which at the
#   official beta2 = 0.999 is 0.15 at step 50, 0.37 at step 300 and 0.65 at step 1000, a warm-up
#   longer than this whole run; at 0.99 it is 0.63 at step 100 and 1 from step ~500.
# - optim.gradient_centralization false: centralisation strips the uniform-shift direction of
#   the gradient of every ReLU-fed layer, and the axis heads' last layers must learn exactly such
#   a shift (the mean object axis); on the single-batch fit and the 400-frame set it halves the
#   steps to a given axis error.
# - lr 1e-3 (10x the official, for batch 8 and 1.5k steps instead of batch 16 and 225k), a
#   50-step linear warm-up, cosine over the last 28 % as official.
# - data.num_points 512 (paper 1028): half the cost per step; head_dropout 0 (no over-fitting at
#   this budget); precise BN over 20 batches (the running statistics otherwise lag the weights).
name: synthetic_demo
seed: 1677330429
model:
  preset: D0
  encoder_channels: [32, 32, 64, 64, 128]
  head_hidden: [128, 64, 64]
  head_dropout: 0.0
data: {root: runs/demo/data, sources: [Real], workers: 1, num_points: 512}
train:
  steps: 1500
  batch_size: 8
  out_dir: runs/demo/train
  checkpoint_every: 250
  log_every: 25
  threads: 2
  tensorboard: true
  precise_bn_batches: 20
optim: {lr: 0.001, warmup_steps: 50, betas: [0.95, 0.99], gradient_centralization: false}
eval: {split: real_test, detections: runs/demo/data/segmentation_results, seed: 1677483078,
       curve_every: 100, curve_samples: 64}
