# CAMERA+Real mixing: each sample comes from CAMERA with probability 0.75, else from REAL275 train
# (a seeded sampler over an honest (frame, instance) index); REAL mean sizes, evaluated on REAL275.
name: camera_real_D0
seed: 1677330429
model: {preset: D0}
data: {root: data/NOCS, sources: [CAMERA, Real], camera_fraction: 0.75, workers: 8}
train: {steps: 225000, batch_size: 16, out_dir: runs/camera_real_D0, checkpoint_every: 15000, log_every: 50}
optim: {lr: 0.0001, warmup_steps: 1000}
eval: {split: real_test, detections: data/segmentation_results, seed: 1677483078}
