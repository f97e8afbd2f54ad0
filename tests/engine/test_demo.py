"""The demo's pieces: the validation split, the learning-curve plot and table, an interrupted run."""

import json

import pytest

from hspose.engine.demo import hold_out_scenes, learning_curve_table, plot_learning_curve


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
