"""The ``hspose evaluate`` job: seeds study, outlier curve, fixed keep-sets, overlays, report."""

import json

import numpy as np
import pytest
import torch
from engine_helpers import tiny_overrides

from hspose.checkpoint import load_model
from hspose.cli import main
from hspose.config import load_config
from hspose.data.datasets import EvalDataset
from hspose.engine.evaluate import evaluate_model
from hspose.engine.train import train
from hspose.inference import default_keep_sets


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
