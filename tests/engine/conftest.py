import pytest


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory):
    """A small prepared synthetic NOCS tree (generator + prepare), shared by the engine tests."""
    from hspose.data.prepare import prepare
    from hspose.synth import generate_dataset

    root = tmp_path_factory.mktemp("synthetic") / "data"
    generate_dataset(root, train_frames=8, test_frames=3, seed=11, workers=1)
    prepare(root, progress=False)
    return root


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
