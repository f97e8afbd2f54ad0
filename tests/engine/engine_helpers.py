"""Helpers of the engine tests (a uniquely named module, see tests/inference/inference_helpers.py)."""


def tiny_overrides(root, out_dir, steps=4, **extra):
    """A model and schedule small enough for CPU tests (same architecture, narrow channels)."""
    values = {
        "model.encoder_channels": "[8, 8, 16, 16, 16]", "model.head_hidden": "[16, 8, 8]",
        "data.root": str(root), "data.num_points": 256, "data.workers": 0,
        "train.steps": steps, "train.batch_size": 2, "train.out_dir": str(out_dir), "train.threads": 1,
        "train.checkpoint_every": 2, "train.log_every": 1, "train.tensorboard": "false",
        "optim.warmup_steps": 2, "eval.detections": str(root / "segmentation_results"),
    }
    values.update(extra)
    return [f"{k}={v}" for k, v in values.items()]
