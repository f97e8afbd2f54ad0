"""The demo's pieces: the validation split, the learning-curve plot and table, the timed training hooks."""

import json
import logging
from types import SimpleNamespace

import pytest
from engine_helpers import tiny_overrides

from hspose.config import load_config
from hspose.engine import demo
from hspose.engine.demo import (
    TimedHook,
    hold_out_scenes,
    learning_curve_table,
    plot_learning_curve,
    run_demo,
    training_time_parts,
)
from hspose.engine.train import Trainer, latest_checkpoint


def _records(path, steps=(0, 100, 200)):
    with open(path, "w") as handle:
        for i, step in enumerate(steps):
            handle.write(json.dumps({"step": step, "y_deg": 80.0 - 30 * i, "x_deg": 90.0 - 35 * i, "t_cm": 3.0 - i,
                                     "constant_y_deg": 15.1, "constant_x_deg": 66.9}) + "\n")


def test_hold_out_scenes_splits_by_scene(tmp_path):
    real = tmp_path / "Real"
    real.mkdir()
    frames = [f"train/scene_{s}/{v:04d}" for s in range(1, 11) for v in range(3)]
    (real / "train_list.txt").write_text("\n".join(frames) + "\n")
    fit, held = hold_out_scenes(tmp_path, every=5)
    fit_frames = (tmp_path / fit).read_text().split()
    held_frames = (tmp_path / held).read_text().split()
    assert sorted(fit_frames + held_frames) == sorted(frames)
    scenes = lambda fs: {f.rsplit("/", 1)[0] for f in fs}  # noqa: E731
    assert scenes(held_frames) == {"train/scene_1", "train/scene_5"} and not scenes(fit_frames) & scenes(held_frames)
    with pytest.raises(ValueError, match="cannot be split"):
        hold_out_scenes(tmp_path, every=1)


def test_learning_curve_plot_and_table(tmp_path):
    curve = tmp_path / "learning_curve.jsonl"
    assert plot_learning_curve(curve, tmp_path / "c.png") is None and learning_curve_table(curve) is None
    _records(curve)
    png = plot_learning_curve(curve, tmp_path / "c.png")
    assert png.stat().st_size > 5000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = learning_curve_table(curve)
    assert "| network, step 0 | 80.0 | 90.0 | 3.00 |" in table
    assert "| network, step 200 | 20.0 | 20.0 | 1.00 |" in table
    assert "| constant predictor (training mean axes) | 15.1 | 66.9 | — |" in table


class _Clock:
    """A stand-in for ``time.perf_counter`` that moves only when a hook says so: no wall clock."""

    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


class _Counting:
    """A hook that counts its moments, spends a known time on the clock in each, and fails on demand."""

    SPENDS = {"before_train": 1.0, "before_step": 2.0, "after_step": 4.0, "after_train": 8.0}

    def __init__(self, clock, fail_after_step=False):
        self.calls, self.clock, self.fail_after_step = [], clock, fail_after_step

    def before_train(self):
        self.calls.append("before_train")
        self.clock.now += self.SPENDS["before_train"]

    def before_step(self):
        self.calls.append("before_step")
        self.clock.now += self.SPENDS["before_step"]

    def after_step(self):
        self.calls.append(("after_step", self.trainer.step))
        self.clock.now += self.SPENDS["after_step"]
        if self.fail_after_step:
            raise RuntimeError("hook failed")

    def after_train(self):
        self.calls.append("after_train")
        self.clock.now += self.SPENDS["after_train"]


def test_timed_hook_forwards_every_moment_and_counts_its_time(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(demo, "time", SimpleNamespace(perf_counter=clock))
    seconds = {}
    inner = _Counting(clock)
    timed = TimedHook(inner, seconds)
    timed.trainer = SimpleNamespace(step=7)  # what register_hooks does
    assert inner.trainer.step == 7 and timed.trainer is inner.trainer
    for moment in ("before_train", "before_step", "after_step", "after_train"):
        getattr(timed, moment)()
    assert inner.calls == ["before_train", "before_step", ("after_step", 7), "after_train"]
    assert seconds == {"_Counting": 15.0}  # 1 + 2 + 4 + 8 s on the clock, exactly
    clock.now += 1000.0  # time outside the hook's moments is not the hook's
    failing = TimedHook(_Counting(clock, fail_after_step=True), seconds)
    failing.trainer = SimpleNamespace(step=1)
    with pytest.raises(RuntimeError, match="hook failed"):
        failing.after_step()
    assert seconds == {"_Counting": 19.0}  # the failed call's 4 s are counted too


def test_training_time_parts_add_up_to_the_stage():
    parts = training_time_parts(100.0, 4.0, {"LearningCurve": 6.0, "PreciseBatchNorm": 3.0,
                                             "PeriodicCheckpointer": 1.5, "ProgressBar": 0.5, "MetricsLogger": 1.0})
    assert parts["curve validation"] == 6.0 and parts["precise BN"] == 3.0 and parts["checkpoints"] == 1.5
    assert parts["data loading (waiting for the worker)"] == 4.0
    assert parts["logging (progress, metrics, TensorBoard)"] == 1.5
    assert next(iter(parts)).startswith("steps") and parts[next(iter(parts))] == 84.0
    assert sum(parts.values()) == pytest.approx(100.0)


def test_timed_default_hooks_train_as_usual(synthetic_root, tmp_path):
    """The demo wraps the trainer's own hooks: they still checkpoint and draw the curve."""
    config = load_config(None, tiny_overrides(synthetic_root, tmp_path, 2, **{"eval.curve_every": 1,
                                                                               "eval.curve_samples": 2}))
    trainer = Trainer(config)
    seconds = {}
    trainer.register_hooks([TimedHook(hook, seconds) for hook in trainer.build_hooks()])
    assert trainer.run()["step"] == 2
    assert latest_checkpoint(tmp_path).name == "step_0000002.pt"
    assert len((tmp_path / "learning_curve.jsonl").read_text().splitlines()) == 3  # steps 0, 1, 2
    assert {"LearningCurve", "PeriodicCheckpointer", "PreciseBatchNorm"} <= set(seconds)
    assert seconds["LearningCurve"] > 0 and seconds["PeriodicCheckpointer"] > 0


@pytest.mark.slow  # synth, prepare, train and the held-out scoring at tiny settings
def test_validate_scores_the_held_out_scenes_and_never_the_test_frames(tmp_path, monkeypatch):
    def no_test_frames(*args, **kwargs):
        raise AssertionError("--validate must not score the test frames")

    monkeypatch.setattr("hspose.engine.evaluate.evaluate_model", no_test_frames)
    tiny = {"model.encoder_channels": "[8, 8, 16, 16, 16]", "model.head_hidden": "[16, 8, 8]", "data.num_points": 128,
            "data.workers": 0, "train.steps": 2, "train.batch_size": 2, "train.threads": 1,
            "train.tensorboard": "false", "train.precise_bn_batches": 1, "eval.curve_every": 1, "eval.curve_samples": 3}
    report = run_demo(tmp_path / "demo", train_frames=10, test_frames=2, workers=1, frames_per_scene=2,
                      overrides=[f"{k}={v}" for k, v in tiny.items()], validate=True)
    assert report == tmp_path / "demo" / "eval" / "validation.md"
    held = (tmp_path / "demo" / "data" / "Real" / "validation_list.txt").read_text().split()
    assert held and all(frame.startswith("train/") for frame in held)
    text = report.read_text()
    count = int(text.split("scored on the ")[1].split(" objects")[0])
    assert count > 0
    rows = [line for line in text.splitlines() if line.startswith("| network, step 2 |")]
    assert len(rows) == 2  # every held-out object, and the curve's last record
    assert "| constant predictor (training mean axes) |" in text and "Training, by part:" in text
    assert (tmp_path / "demo" / "eval" / "learning_curve.png").is_file()


@pytest.mark.slow  # synth, prepare, train, two evaluations: the whole demo at tiny settings
def test_the_default_demo_path_writes_every_section_the_readme_shows(tmp_path, caplog, monkeypatch):
    """``make demo``'s path (synth, prepare, train, evaluate, report) at tiny settings: the report
    and the printed summary hold what the README says the demo shows."""
    calls = []
    plot = demo.plot_training_curve

    def spy(metrics_path, out_path):
        calls.append(metrics_path)
        return plot(metrics_path, out_path)

    monkeypatch.setattr(demo, "plot_training_curve", spy)
    caplog.set_level(logging.INFO, logger="hspose.demo")
    tiny = {"model.encoder_channels": "[8, 8, 16, 16, 16]", "model.head_hidden": "[16, 8, 8]", "data.num_points": 128,
            "data.workers": 0, "train.steps": 2, "train.batch_size": 2, "train.threads": 1, "train.log_every": 1,
            "train.tensorboard": "false", "train.precise_bn_batches": 1, "eval.curve_every": 1, "eval.curve_samples": 3}
    out = tmp_path / "demo"
    report = run_demo(out, train_frames=10, test_frames=2, workers=1, frames_per_scene=2,
                      overrides=[f"{k}={v}" for k, v in tiny.items()])
    assert report == out / "eval" / "report.md"
    assert calls == [out / "train" / "metrics.jsonl"]
    text = report.read_text()
    for heading in ("## Results", "### Pose AP with box-IoU matching", "## Speed", "## AP curves",
                    "## Learning curve (3 fixed objects of the held-out test frames, ground-truth masks)",
                    "## Training loss", "## Before training (step 0), same frames and seed",
                    "## Wall time of this run", "## What this is"):
        assert heading in text, heading
    # the metric table: IoU25/50/75 by the legacy and the box IoU, then 5°2cm … 10cm
    header = next(line for line in text.splitlines() if line.startswith("| category |"))
    for column in ("IoU25 IoU (NOCS)", "IoU50 IoU (NOCS)", "IoU75 IoU (NOCS)", "IoU25 IoU (box)", "IoU75 IoU (box)",
                   "5°2cm", "5°5cm", "10°2cm", "10°5cm", "10°10cm", "5°", "10°", "2cm", "5cm", "10cm"):
        assert f" {column} |" in header, column
    assert all(f"| {row} |" in text for row in ("mean", "bottle", "bowl", "camera", "can", "laptop", "mug"))
    # the learning curve beside the constant predictor, and the wall time of each stage
    assert "| network, step 2 |" in text and "| constant predictor (training mean axes) |" in text
    for stage in ("- synth:", "- prepare:", "- train:", "- evaluate:", "- evaluate untrained:"):
        assert stage in text, stage
    assert "Training, by part:" in text
    for name in ("training_loss.png", "learning_curve.png", "nocs_ap_vs_rotation.png", "metrics.json"):
        assert (out / "eval" / name).stat().st_size > 0, name
    assert (out / "eval" / "training_loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(list((out / "eval" / "results").glob("results_test_*.pkl"))) == 2
    # the closing summary is logged (the CLI's console handler shows it)
    printed = "\n".join(r.getMessage() for r in caplog.records if r.name == "hspose.demo")
    assert "IoU25 IoU (NOCS)" in printed and "IoU25 IoU (box)" in printed and "10cm" in printed
    assert "wall time: synth" in printed and "held-out median errors" in printed
    for path in ("report:", "checkpoint:", "results:"):
        assert path in printed, path
