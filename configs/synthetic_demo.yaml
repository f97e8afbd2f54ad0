# The `make demo` run: a narrow HS-Pose (the D0 architecture with fewer channels) trained on the
# synthetic set within a CPU budget (2 cores, <= 20 minutes including set-up), so that it shows
# orientation learned; it is not meant to reach the paper's accuracy (docs/results-synthetic.md).
#
# A short-budget recipe, not the paper's (configs/real275_*.yaml keep the official one):
# - optim.betas [0.95, 0.99]: RAdam's variance rectifier scales every step by r_t, which at the
#   official beta2 = 0.999 is 0.15 at step 50, 0.37 at step 300 and 0.65 at step 1000, a warm-up
#   as long as this whole run; at 0.99 it is 0.63 at step 100 and 1 from step ~500.
# - optim.gradient_centralization false: centralisation strips the uniform-shift direction of
#   the gradient of every ReLU-fed layer; the axis heads' last layers must learn such a shift
#   (the mean object axis). Issue 13 measured it alone halving the steps on the 400-frame set.
#   Both together, on one fixed batch of 8 training samples (benchmarks/single_batch_fit.py):
#   median y/x-axis error 5.7°/3.1° at step 280 against 30.0°/5.1° with the official settings.
# - lr 1e-3 (10x the official, for batch 8 and 1.5k steps instead of batch 16 and 225k), a
#   50-step linear warm-up, cosine over the last 28 % as official.
# - data.num_points 512 (paper 1028): half the cost per step; head_dropout 0 (no over-fitting at
#   this budget); precise BN over 20 batches (the running statistics otherwise lag the weights).
# - train.steps 1900 (was 1500): what the budget affords since the native CPU kernels
#   (src/hspose/ops/native; ~0.42 s per step measured on a quiet 2-core machine): fresh-clone `make setup` 77 s,
#   synth ~31 s, prepare ~40 s, evaluation ~25 s leave ~17 min for training within 20 min minus a
#   1.5-min margin; 1900 steps x 0.42 s + curve validation, precise BN and checkpoints ~14 min
#   (docs/demo.md has the measured breakdown).
# Chosen on the validation split (`hspose demo --validate`: trained without every 5th training
# scene, scored on those scenes' 365 objects; the test frames are never scored there), both at 1900
# steps:
#   A  lr 1e-3, warm-up 50 (this file): held-out median y 5.2°, x 18.6° (constant predictor 12.0°,
#      87.4°), translation 1.24 cm.
#   B  lr 2e-3, warm-up 100: y 5.6°, x 19.5°, translation 1.42 cm; a noisier curve (x axis
#      42.8°-95.7° over steps 500-1000 against A's 34.9°-57.4°, 64 fixed held-out objects).
#   A kept: better on all three; doubling the learning rate did not speed up the lagging x axis.
name: synthetic_demo
seed: 1677330429
model:
  preset: D0
  encoder_channels: [32, 32, 64, 64, 128]
  head_hidden: [128, 64, 64]
  head_dropout: 0.0
data: {root: runs/demo/data, sources: [Real], workers: 1, num_points: 512}
train:
  steps: 1900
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
