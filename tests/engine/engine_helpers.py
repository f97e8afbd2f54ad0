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


def paused_train_cmd(step, marker, *hspose_args):
    """The command running ``hspose`` with training held right after step ``step``'s checkpoint
    (``paused_train.py``), ``marker`` written once it is held."""
    import sys
    from pathlib import Path

    return [sys.executable, str(Path(__file__).with_name("paused_train.py")), str(step), str(marker), *hspose_args]


def kill_run(proc) -> None:
    """SIGKILL a run started with ``start_new_session=True``: its whole process group, the trainer
    and its loader workers at once, as a crash or the OOM killer takes a job. (Killing the trainer
    alone leaves forked workers holding its run-folder lock until they notice, seconds later.)"""
    import os
    import signal

    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def wait_for(ready, proc, what: str) -> None:
    """Poll until ``ready()`` is true (an event the run produces: a file, a logged line); fail at
    once, naming ``what``, if the process ends first. No deadline: how long a run takes is the
    machine's business (a hung run is the test runner's timeout to report)."""
    import time

    while not ready():
        code = proc.poll()
        if code is not None:
            raise AssertionError(f"the run ended (exit status {code}) before {what}")
        time.sleep(0.02)
