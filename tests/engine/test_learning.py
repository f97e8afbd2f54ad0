"""Learning you can see, guarded in CI: a single batch is fitted, and a tiny set beats the
constant-direction predictor. A flipped sign, a broken label or axis convention, a detached
tensor or a dead loss term makes these fail.

Both use the short-budget optimiser settings of configs/synthetic_demo.yaml (RAdam beta2 0.99, no
gradient centralisation): with the official ones the same budgets do not suffice (measured in
issue 13's closing note: single batch at 280 steps, 30° against 5.7° median y-axis error).

Cost: 128 points per cloud (the demo: 512) make a step about 0.6 of one at 256 and keep three
resolutions (128 → 32 → 8 points). Measured on the shared 2-core machine (issue 13's closing note): about 27 s
of CPU for the single-batch fit, 45 s in the main process plus the loader worker's image decoding
for the tiny set. The measured values and their thresholds are printed (``pytest -s``).
"""

import json

import pytest
import torch
from engine_helpers import tiny_overrides

from hspose.config import load_config
from hspose.engine.hooks import axis_errors_deg
from hspose.engine.train import Trainer, collate, train
from hspose.losses._common import rotational_y

pytestmark = pytest.mark.slow  # each trains a network for tens of seconds

SHORT_BUDGET = {"optim.betas": "[0.95, 0.99]", "optim.gradient_centralization": "false", "model.head_dropout": 0.0,
                "model.encoder_channels": "[16, 16, 32, 32, 64]", "model.head_hidden": "[64, 32, 32]",
                "data.num_points": 128, "optim.lr": 5e-3, "optim.warmup_steps": 20, "train.batch_size": 8}
NO_AUGMENTATION = {"augment.p_box": 0, "augment.p_pose": 0, "augment.p_cage": 0, "augment.p_stretch": 0}
FIT_STEPS = 200
FIT_LIMIT_DEG = 3.0
TINY_STEPS = 300


def _precise_bn_on(model, batch, passes=4):
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None
    model.train()
    generator = torch.Generator().manual_seed(123)
    with torch.no_grad():
        for _ in range(passes):
            model(batch.points, batch.category, generator=generator)
    model.eval()


def test_single_batch_fit(synthetic_root, tmp_path):
    """One fixed batch of 8 training samples, no augmentation or dropout: < 3° median y and x error
    in eval mode (BatchNorm statistics of the batch) with pooling keep-sets never seen in training."""
    overrides = tiny_overrides(synthetic_root, tmp_path, FIT_STEPS, **SHORT_BUDGET, **NO_AUGMENTATION,
                               **{"train.threads": 2})
    trainer = Trainer(load_config(None, overrides))
    dataset, _ = trainer.datasets()
    # the first 8 items of the index: every category of the fixture, and mugs with and without a
    # visible handle, so that half the batch has a defined x axis
    batch = collate([dataset[i] for i in range(8)])
    x_valid = (~rotational_y(batch.symmetry)).numpy()
    assert x_valid.sum() >= 3 and (~x_valid).sum() >= 3, "the batch should mix symmetric and asymmetric objects"
    assert len(set(batch.category.tolist())) >= 3, batch.category.tolist()
    for _ in range(FIT_STEPS):
        trainer.train_step(batch)
    _precise_bn_on(trainer.model, batch)
    with torch.no_grad():
        out = trainer.model(batch.points, batch.category, generator=torch.Generator().manual_seed(987))
    errors = axis_errors_deg(out.axis_y.double().numpy(), out.axis_x.double().numpy(), out.translation.numpy(),
                             batch.rotation.double().numpy(), batch.translation.numpy(), x_valid)
    print(f"\nsingle batch, step {FIT_STEPS}: median y {errors['y_deg']:.2f}°, x {errors['x_deg']:.2f}° "
          f"(limit {FIT_LIMIT_DEG}°)")
    assert errors["y_deg"] < FIT_LIMIT_DEG and errors["x_deg"] < FIT_LIMIT_DEG, errors


def test_tiny_set_beats_half_the_constant_predictor(synthetic_root, tmp_path):
    """The whole training loop (augmentation and mask noise off) on a tiny set, 4 frames: its
    training samples' median y-axis error falls below half that of the constant predictor (the
    training set's mean y axis) on the same samples."""
    frames = (synthetic_root / "Real" / "train_list.txt").read_text().split()[:4]
    tiny_list = tmp_path / "tiny_train_list.txt"
    tiny_list.write_text("\n".join(frames) + "\n")
    steps = TINY_STEPS
    out = tmp_path / "run"
    # One loader worker decodes the images (40 % of a step's CPU) on one core while the step runs
    # single-threaded on the other.
    overrides = tiny_overrides(synthetic_root, out, steps, **SHORT_BUDGET, **NO_AUGMENTATION, **{
        "data.mask_noise_p": 0.0, "data.workers": 1, "train.threads": 1,
        "train.checkpoint_every": steps, "train.log_every": 50, "train.precise_bn_batches": 8,
        "data.train_list": str(tiny_list), "eval.curve_every": steps, "eval.curve_list": str(tiny_list),
        "eval.curve_samples": 1000})
    train(load_config(None, overrides))
    records = [json.loads(line) for line in (out / "learning_curve.jsonl").read_text().splitlines()]
    first, last = records[0], records[-1]
    assert first["step"] == 0 and last["step"] == steps
    print(f"\ntiny set: median y {first['y_deg']:.2f}° at step 0, {last['y_deg']:.2f}° at step {steps}; "
          f"constant predictor {last['constant_y_deg']:.2f}° (limit half: {0.5 * last['constant_y_deg']:.2f}°)")
    assert first["y_deg"] > 0.5 * first["constant_y_deg"], "the untrained model should not already pass"
    assert last["y_deg"] < 0.5 * last["constant_y_deg"], last
