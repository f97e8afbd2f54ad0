"""Single-batch fit: how fast a recipe fits one fixed batch of 8 training samples (issue 13).

    python benchmarks/single_batch_fit.py DATA_ROOT STEPS [KEY=VALUE ...]

The narrow D0 (encoder 16/16/32/32/64, heads 64/32/32 unless overridden), augmentation and
dropout off, 256 points, batch 8, lr 1e-3; any config key can be overridden (``optim.betas=[0.95,
0.99]``, ``optim.gradient_centralization=false``). Every STEPS/10 steps it prints the median y-axis
and x-axis errors (x: objects with a defined x axis) of the batch in eval mode after recomputing
the BatchNorm statistics on the batch, with pooling keep-sets never used in training. Numbers in
docs/demo.md ("Why the short recipe departs from the official one") come from

    python benchmarks/single_batch_fit.py runs/data20 400
    python benchmarks/single_batch_fit.py runs/data20 400 "optim.betas=[0.95, 0.99]" optim.gradient_centralization=false

on a 20-frame synthetic set (``hspose synth --out runs/data20 --train-frames 20 --test-frames 10
--frames-per-scene 5`` + ``hspose prepare --root runs/data20``).
"""

from __future__ import annotations

import copy
import os
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from hspose.config import load_config  # noqa: E402
from hspose.engine.train import Trainer, collate  # noqa: E402
from hspose.losses._common import rotational_y  # noqa: E402


def median_errors(model, batch, seed: int) -> tuple[float, float]:
    """Median y/x-axis errors (°) in eval mode, BatchNorm statistics recomputed on the batch."""
    model = copy.deepcopy(model)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.reset_running_stats()
            m.momentum = None
    model.train()
    generator = torch.Generator().manual_seed(1234)
    with torch.no_grad():
        for _ in range(4):
            model(batch.points, batch.category, generator=generator)
        model.eval()
        out = model(batch.points, batch.category, generator=torch.Generator().manual_seed(seed))

    def angle(a, b):
        return torch.rad2deg(torch.arccos((a * b).sum(-1).clamp(-1, 1)))

    valid = ~rotational_y(batch.symmetry)
    return (float(angle(out.axis_y, batch.rotation[..., 1]).median()),
            float(angle(out.axis_x, batch.rotation[..., 0])[valid].median()))


def main(root: str, steps: int, *overrides: str) -> None:
    torch.set_num_threads(2)
    values = {"model.encoder_channels": "[16, 16, 32, 32, 64]", "model.head_hidden": "[64, 32, 32]",
              "model.head_dropout": 0.0, "data.root": root, "data.num_points": 256, "data.workers": 0,
              "train.steps": steps, "train.batch_size": 8, "train.out_dir": "runs/single_batch_fit",
              "train.tensorboard": "false", "optim.lr": 1e-3, "optim.warmup_steps": 20,
              "augment.p_box": 0, "augment.p_pose": 0, "augment.p_cage": 0, "augment.p_stretch": 0}
    for item in overrides:
        key, value = item.split("=", 1)
        values[key] = value
    trainer = Trainer(load_config(None, [f"{k}={v}" for k, v in values.items()]))
    dataset, _ = trainer.datasets()
    items = list(range(0, len(dataset), max(1, len(dataset) // 8)))[:8]
    batch = collate([dataset[i] for i in items])
    print("categories", batch.category.tolist())
    for step in range(1, steps + 1):
        loss = trainer.train_step(batch)[0]["total"]
        if step % max(1, steps // 10) == 0 or step == steps:
            y, x = median_errors(trainer.model, batch, seed=99)
            print(f"step {step} loss {loss:.3f} median y {y:.1f}° x {x:.1f}°", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), *sys.argv[3:])
