"""The ``hspose evaluate`` job: seeds study, outlier curve, fixed keep-sets, overlays, report."""

import json

import numpy as np
import pytest
import torch
from engine_helpers import tiny_overrides
from ground_truth_oracle import GroundTruthOracle

import hspose.checkpoint
from hspose.checkpoint import load_model
from hspose.cli import main
from hspose.config import load_config
from hspose.data.datasets import EvalDataset
from hspose.engine.evaluate import evaluate_model
from hspose.engine.train import train
from hspose.inference import default_keep_sets

pytestmark = pytest.mark.slow  # a training run and a dozen evaluations of the test split


@pytest.fixture(scope="module")
def trained(synthetic_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval_job")
    overrides = tiny_overrides(synthetic_root, out / "train", 2)
    config = load_config(None, overrides)
    train(config)
    return {"config": config, "overrides": overrides, "checkpoint": out / "train" / "checkpoints" / "step_0000002.pt",
            "out": out}


def test_fixed_keep_sets_pool_every_frame_with_the_exported_default(trained):
    config, model = trained["config"], load_model(trained["checkpoint"])
    fixed = evaluate_model(model, config, split="real_test", seed=3, fixed_keep_sets=True)
    again = evaluate_model(model, config, split="real_test", seed=3, fixed_keep_sets=True)
    random = evaluate_model(model, config, split="real_test", seed=3)
    assert all(np.array_equal(a["pred_RTs"], b["pred_RTs"]) for a, b in zip(fixed["frames"], again["frames"]))
    assert any(not np.allclose(a["pred_RTs"], b["pred_RTs"]) for a, b in zip(fixed["frames"], random["frames"]))
    # frame 0 by hand: the same sampled cloud, the default keep-sets injected
    frame = EvalDataset(config.data.root, "real_test", use_gt_masks=True, num_points=config.data.num_points,
                        seed=3, mean_size_source=config.data.mean_size_source)[0]
    keep1, keep2 = default_keep_sets(config.data.num_points, model.config.pool_rate)
    with torch.inference_mode():
        out = model.eval()(frame.points, frame.category, neighbors={"pool1_keep": keep1, "pool2_keep": keep2})
    np.testing.assert_allclose(fixed["frames"][0]["pred_RTs"][:, :3, :3], out.rotation.double().numpy(), atol=1e-6)
    np.testing.assert_allclose(fixed["frames"][0]["pred_RTs"][:, :3, 3], out.translation.double().numpy(), atol=1e-6)


def test_evaluate_cli_writes_every_study(trained, capsys):
    out = trained["out"] / "report"
    args = ["evaluate", "unused.yaml", "--checkpoint", str(trained["checkpoint"]), "--gt-masks", "--seeds", "2",
            "--fixed-keep-sets", "--outlier-ratios", "0,0.3", "--visualize", "1", "--out", str(out)]
    for item in trained["overrides"]:
        args += ["--set", item]
    (trained["out"] / "unused.yaml").write_text("{}\n")
    args[1] = str(trained["out"] / "unused.yaml")
    assert main(args) == 0
    report = (out / "report.md").read_text()
    assert "Mean ± std over 2 evaluation seeds" in report
    assert "fixed keep-sets (exported default)" in report and "random keep-sets (seed" in report
    seeds = json.loads((out / "metrics_seeds.json").read_text())
    mean, std = seeds["mean"]["IoU25"]
    assert 0.0 <= mean <= 100.0 and std >= 0.0
    fixed = json.loads((out / "metrics_fixed_keep_sets.json").read_text())
    assert 0.0 <= fixed["mean"]["IoU50"] <= 1.0
    curve = json.loads((out / "outlier_robustness.json").read_text())
    label = trained["checkpoint"].stem
    assert set(curve[label]) == {"0.0", "0.3"} and (out / "outlier_robustness.png").stat().st_size > 0
    assert list((out / "overlays").glob("*.png"))
    summary = json.loads((out / "evaluate_summary.json").read_text())
    assert summary["fixed_keep_sets"][label]["mean"] == fixed["mean"]
    assert "report:" in capsys.readouterr().out
    # Every study holds the values evaluate_model gives for its seed, keep-sets and outlier ratio.
    config, model = trained["config"], load_model(trained["checkpoint"])
    base = config.eval.seed
    runs = [evaluate_model(model, config, split="real_test", seed=base + s)["metrics"].summary() for s in (0, 1)]
    for row in ("mean", "camera", "mug"):
        for key in ("IoU25", "IoU50", "5°2cm", "10°5cm"):
            values = [100 * r[row][key] for r in runs]
            assert seeds[row][key] == pytest.approx([np.mean(values), np.std(values)], abs=1e-9), (row, key)
    assert summary["metrics"][label] == runs[0]
    assert fixed == evaluate_model(model, config, split="real_test", seed=base, fixed_keep_sets=True)[
        "metrics"].summary()
    assert curve[label]["0.0"] == runs[0]["mean"]
    assert curve[label]["0.3"] == evaluate_model(model, config, split="real_test", seed=base, outlier_ratio=0.3)[
        "metrics"].summary()["mean"]


def test_evaluate_cli_on_ground_truth_poses_writes_the_known_values(synthetic_root, tmp_path, monkeypatch):
    """The job on an oracle model that answers with the ground-truth poses: every study's every
    number is known. Each category with ground truth scores 1 (the synthetic test frames hold no
    bowl, which scores 0 and counts in the mean: 5/6), whatever the seed, the keep-sets or 30 %
    outliers in the clouds; the seeds table is in percent with a zero spread."""
    frames = [EvalDataset(synthetic_root, "real_test", use_gt_masks=True)[i] for i in range(3)]
    oracle = GroundTruthOracle(frames)
    monkeypatch.setattr(hspose.checkpoint, "load_model", lambda path, device="cpu": oracle)
    checkpoint = tmp_path / "oracle.pt"
    checkpoint.write_bytes(b"stands for the oracle")
    (tmp_path / "config.yaml").write_text("{}\n")
    out = tmp_path / "report"
    args = ["evaluate", str(tmp_path / "config.yaml"), "--checkpoint", str(checkpoint), "--gt-masks", "--seeds", "2",
            "--fixed-keep-sets", "--outlier-ratios", "0,0.3", "--out", str(out)]
    for item in tiny_overrides(synthetic_root, tmp_path / "train", 2):
        args += ["--set", item]
    assert main(args) == 0
    assert oracle.answers["spurious"] == 0
    keys = ("IoU25", "IoU50", "IoU75", "5°2cm", "5°5cm", "10°2cm", "10°5cm", "10°10cm", "5°", "10°", "2cm", "5cm",
            "10cm")
    seeds = json.loads((out / "metrics_seeds.json").read_text())
    for row in ("mean", "bottle", "bowl", "camera", "can", "laptop", "mug"):
        expected = {"mean": 100 * 5 / 6, "bowl": 0.0}.get(row, 100.0)
        for key in keys:
            assert seeds[row][key] == pytest.approx([expected, 0.0], abs=1e-9), (row, key)
    fixed = json.loads((out / "metrics_fixed_keep_sets.json").read_text())
    curve = json.loads((out / "outlier_robustness.json").read_text())["oracle"]
    summary = json.loads((out / "evaluate_summary.json").read_text())
    for means in (fixed["mean"], curve["0.0"], curve["0.3"], summary["metrics"]["oracle"]["mean"]):
        assert set(means) == set(keys)
        assert all(v == pytest.approx(5 / 6, abs=1e-12) for v in means.values()), means
    assert fixed["camera"] == {k: 1.0 for k in keys} and fixed["bowl"] == {k: 0.0 for k in keys}
    report = (out / "report.md").read_text()
    mean_row = next(line for line in report.splitlines() if line.startswith("| mean |"))
    assert set(c.strip() for c in mean_row.strip("|").split("|")[1:]) == {"83.3"}
