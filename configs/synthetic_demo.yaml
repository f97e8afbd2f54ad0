# The `make demo` run: a narrow HS-Pose (the D0 architecture with fewer channels) trained on the
# synthetic set within a CPU budget (2 cores, <= 13 minutes including set-up), so that it shows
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
# - lr 1e-3 (10x the official, for batch 8 and a few thousand steps instead of batch 16 and 225k),
#   a 50-step linear warm-up, then cosine annealing over the second half (optim.anneal_start 0.5;
#   the official anneals over the last 28 %).
# - data.num_points 512 (paper 1028): half the cost per step; head_dropout 0 (no over-fitting at
#   this budget); precise BN over 20 batches (the running statistics otherwise lag the weights).
# - model.reconstruction_hidden / box_face_hidden at a quarter of the official widths: the
#   training-only branches are not narrowed with encoder_channels, and at the official widths
#   they took more than half of this network's training step (0.53 s against 0.22 s per step,
#   interleaved in one process).
# - train.steps 2400: what the budget affords (13 minutes on a 2-core machine, so that one 1.5x
#   slower stays under 20). A fresh-clone `make demo` took 9 min 25 s on a quiet 2-core machine,
#   0.19 s per step (docs/demo.md has the measured breakdown).
# Chosen on the validation split (`hspose demo --validate`: trained without every 5th training
# scene, scored on those scenes' 365 objects; the test frames are never scored there). Held-out
# median y axis / x axis / translation (constant predictor: 12.0° / 87.4°):
#   official branch widths, anneal over the last 28 %, 1900 steps:  5.2° / 18.6° / 1.24 cm
#   (lr 2e-3 with warm-up 100 instead: 5.6° / 19.5° / 1.42 cm)
#   quarter branch widths, the same schedule, 1900 steps:            5.4° / 20.2° / 1.34 cm
#   quarter branch widths, anneal over the second half, 2000 steps:  5.2° / 19.3° / 1.33 cm
#   The quarter widths cost little accuracy at less than half the time per step; the longer
#   anneal was kept, and the time saved buys steps.
name: synthetic_demo
seed: 1677330429
model:
  preset: D0
  encoder_channels: [32, 32, 64, 64, 128]
  head_hidden: [128, 64, 64]
  head_dropout: 0.0
  reconstruction_hidden: [128, 128, 64]
  box_face_hidden: [128, 64, 32]
data: {root: runs/demo/data, sources: [Real], workers: 1, num_points: 512}
train:
  steps: 2400
  batch_size: 8
  out_dir: runs/demo/train
  checkpoint_every: 250
  log_every: 25
  threads: 2
  tensorboard: true
  precise_bn_batches: 20
optim: {lr: 0.001, warmup_steps: 50, anneal_start: 0.5, betas: [0.95, 0.99], gradient_centralization: false}
eval: {split: real_test, detections: runs/demo/data/segmentation_results, seed: 1677483078,
       curve_every: 100, curve_samples: 64}
