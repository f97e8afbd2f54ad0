"""Result files, the report (table, report.md, metrics.json, PNGs), plots and the CLI."""

import json
import os
import pickle

import numpy as np
import pytest
from nocs_cases import load_case

from hspose.cli import main
from hspose.evaluation import compute_nocs_map, load_frame_results, save_frame_result
from hspose.evaluation.plots import plot_ap_curves, plot_metric_vs_outlier_ratio
from hspose.evaluation.report import format_table, write_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def noisy():
    frames, _ = load_case("noisy")
    return frames, compute_nocs_map(frames), compute_nocs_map(frames, iou="box")


def test_save_and_load_round_trip(tmp_path, noisy):
    frames = noisy[0][:3]
    for i, f in enumerate(frames):
        save_frame_result(tmp_path / f"results_test_scene_1_{i:04d}.pkl", f)
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]  # temp files replaced
    loaded = load_frame_results(tmp_path)
    assert [f["_file"] for f in loaded] == [f"results_test_scene_1_{i:04d}.pkl" for i in range(3)]
    for a, b in zip(frames, loaded):
        for key in ("gt_RTs", "pred_RTs", "pred_scores", "gt_class_ids"):
            assert np.array_equal(a[key], b[key])


def test_save_rejects_bad_frame_and_load_names_the_file(tmp_path, noisy):
    bad = dict(noisy[0][0])
    bad.pop("pred_scores")
    with pytest.raises(ValueError, match="missing key"):
        save_frame_result(tmp_path / "x.pkl", bad)
    assert not list(tmp_path.iterdir())
    with open(tmp_path / "results_test_scene_2_0007.pkl", "wb") as handle:
        pickle.dump(bad, handle)
    with pytest.raises(ValueError, match="results_test_scene_2_0007.pkl: missing key"):
        load_frame_results(tmp_path)
    with pytest.raises(FileNotFoundError):
        load_frame_results(tmp_path / "nope")


def test_format_table_labels_both_ious_and_prints_summary(noisy):
    _, nocs, box = noisy
    table = format_table(nocs, box)
    header = table.splitlines()[0]
    assert "IoU50 IoU (NOCS)" in header and "IoU50 IoU (box)" in header and "5°2cm" in header
    mean_row = table.splitlines()[2].split("|")
    assert mean_row[1].strip() == "mean"
    assert mean_row[2].strip() == f"{100 * nocs.summary()['mean']['IoU25']:.1f}"
    assert len(table.splitlines()) == 2 + 7


def test_write_report_files(tmp_path, noisy):
    _, nocs, box = noisy
    report = write_report(
        tmp_path,
        nocs,
        box,
        title="t",
        extra_sections={"Notes": "hello"},
        speed={"hardware": "cpu", "fps": 12.5},
    )
    text = report.read_text()
    assert "# t" in text and "## Notes" in text and "hello" in text and "| fps | 12.500 |" in text
    data = json.loads((tmp_path / "metrics.json").read_text())
    assert data["nocs"]["summary"]["mean"]["IoU50"] == pytest.approx(nocs.summary()["mean"]["IoU50"])
    assert np.array(data["box"]["pose_ap"], dtype=float).shape == (7, 62, 22)
    for kind in ("nocs", "box"):
        for curve in ("rotation", "translation", "iou"):
            png = tmp_path / f"{kind}_ap_vs_{curve}.png"
            assert png.read_bytes()[:8] == PNG_MAGIC and f"({png.name})" in text


def test_plots(tmp_path, noisy):
    _, nocs, _ = noisy
    assert len(plot_ap_curves(nocs, tmp_path, prefix="x_")) == 3
    results = {
        "HS-Pose": {0.0: nocs.summary(), 0.2: {"IoU50": 0.5, "5°2cm": 0.3}},
        "GPV-Pose": {0.0: {"IoU50": 0.6, "5°2cm": 0.2}, 0.2: {"IoU50": 0.4, "5°2cm": 0.1}},
    }
    out = plot_metric_vs_outlier_ratio(results, ["IoU50", "5°2cm"], tmp_path / "noise.png")
    assert out.read_bytes()[:8] == PNG_MAGIC
    with pytest.raises(ValueError, match="metric '10°5cm' missing"):
        plot_metric_vs_outlier_ratio({"a": {0.0: {"IoU50": 1.0}}}, ["10°5cm"], tmp_path / "bad.png")


def test_cli_evaluate_results(tmp_path, capsys, noisy):
    frames = noisy[0]
    results = tmp_path / "REAL275"
    for i, f in enumerate(frames):
        save_frame_result(results / f"results_test_scene_{1 + i // 10}_{i % 10:04d}.pkl", f)
    out = tmp_path / "report"
    assert main(["evaluate-results", str(results), "--out", str(out), "--iou", "both"]) == 0
    printed = capsys.readouterr().out
    assert "IoU25 IoU (NOCS)" in printed and "IoU25 IoU (box)" in printed
    assert f"{100 * noisy[1].summary()['mean']['10°5cm']:.1f}" in printed
    assert (out / "report.md").exists() and (out / "metrics.json").exists()
    assert (out / "nocs_ap_vs_rotation.png").exists() and (out / "box_ap_vs_iou.png").exists()
    # Bad input: a one-line error and exit status 2, never a traceback.
    assert main(["evaluate-results", str(tmp_path / "missing")]) == 2
