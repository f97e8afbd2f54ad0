"""The study script's pure parts: the direction table, the row definitions and the generated report."""

import json
import re

import pytest
from benchmark_scripts import load_benchmark_script


@pytest.fixture(scope="module")
def study():
    return load_benchmark_script("study_synthetic")


@pytest.mark.parametrize("ours,noise,paper,cell", [
    (2.0, 0.5, 3.0, "="), (-2.0, 0.5, -1.0, "="), (2.0, 0.5, -3.0, "≠"), (-2.0, 0.5, 1.0, "≠"),
    (2.0, 0.5, 0.0, "·"),   # the paper did not move: never "=" (issue 13)
    (-2.0, 0.5, 0.0, "·"), (0.3, 0.5, 3.0, "·"), (0.0, 0.0, 3.0, "·"), (0.5, 0.5, 3.0, "·"),
    (float("nan"), 0.5, 3.0, "·"),  # no detection scored: not a direction
])
def test_direction_cell(study, ours, noise, paper, cell):
    assert study.direction_cell(ours, noise, paper) == cell


def test_neighbour_rows_set_both_counts(study):
    for k in (5, 10, 20, 40):
        overrides = study.row_model(f"K{k}")
        assert overrides == ["model.preset=D0", f"model.num_neighbors={k}", f"model.context_neighbors={k}"]
    assert study.row_model("A0") == ["model.preset=A0"]
    with pytest.raises(ValueError, match="unknown row 'K7'"):
        study.row_model("K7")


def test_rows_load_with_the_study_config(study, tmp_path):
    class Args:
        config = study.ROOT / "configs" / "study_synthetic.yaml"
        steps = 7
        out = tmp_path

    config = study.row_config(Args, "K40")
    assert config.model["num_neighbors"] == 40 and config.model["context_neighbors"] == 40
    assert config.train.steps == 7 and config.optim.betas == [0.95, 0.99]


def test_identical_rows_are_trained_once(study, tmp_path):
    class Args:
        config = study.ROOT / "configs" / "study_synthetic.yaml"
        steps = 7
        out = tmp_path

    same = study.trained_as(Args, ["A0", "D0", "E0", "K5", "K10", "K20", "K40"])
    assert same == {"A0": "A0", "D0": "D0", "E0": "E0", "K5": "K5", "K10": "D0", "K20": "E0", "K40": "K40"}


def _row(study, iou75, std=0.5, **others):
    values = {m: 10.0 for m in study.METRICS}
    values.update(others, IoU75=iou75)
    return {"stats": {"mean": {m: (v, std) for m, v in values.items()}}}


def test_paper_order_pairs_counts_agreement_noise_and_ties(study):
    # Paper IoU75: A0 64.4 < B1 67.7 < B0 73.1; IoU25: A0 = B0 = B1 (84.2).
    rows = {"A0": _row(study, 10.0), "B0": _row(study, 20.0), "B1": _row(study, 5.0),
            "D0": _row(study, 20.3), "K10": {**_row(study, 99.0), "same_network_as": "D0"}}
    pairs = study.paper_order_pairs(rows, "IoU75")
    assert sorted(pairs["agree"]) == [("B0", "A0"), ("B0", "B1"), ("D0", "A0"), ("D0", "B1")]
    assert pairs["disagree"] == [("B1", "A0")]          # paper B1 > A0, here 5 < 10
    assert pairs["within_noise"] == [("D0", "B0")]      # 20.3 vs 20.0, std 0.5
    assert pairs["paper_tie"] == []
    ties = study.paper_order_pairs(rows, "IoU25")
    assert ("B0", "A0") in ties["paper_tie"] or ("A0", "B0") in ties["paper_tie"]
    rows["B1"]["stats"]["mean"]["IoU75"] = (float("nan"), float("nan"))
    assert ("B1", "A0") in study.paper_order_pairs(rows, "IoU75")["within_noise"]


def _results(study):
    rows = {"A0": _row(study, 30.0, **{"10°5cm": 25.0, "5°5cm": 9.0}),
            "D0": _row(study, 34.0, **{"10°5cm": 31.0, "5°5cm": 12.0}),
            "K5": _row(study, 28.0, **{"5°2cm": 4.0, "5°5cm": 8.0}),
            "K10": {**_row(study, 34.0, **{"10°5cm": 31.0, "5°5cm": 12.0}), "same_network_as": "D0"}}
    curve = lambda clean, dirty: {"0.0": {m: clean for m in study.OUTLIER_METRICS},  # noqa: E731
                                  "0.4": {m: dirty for m in study.OUTLIER_METRICS}}
    return {"command": "python benchmarks/study_synthetic.py", "wall_s": {"data": 60.0},
            "setup": {"config": "study_synthetic.yaml", "steps": 1500, "rows": ["A0", "D0", "K5", "K10"],
                      "data_seed": 7, "train_frames": 400, "test_frames": 60, "frames_per_scene": 5,
                      "eval_seeds": 3, "num_points": 512, "eval_seed": 1677483078},
            "rows": rows, "outliers": {"A0": curve(0.5, 0.2), "D0": curve(0.6, 0.3)},
            "keep_sets": {"D0": {"IoU50": 0.123, "10°5cm": 0.321}}}


def test_findings_take_their_numbers_from_the_results(study):
    text = "\n".join(study.findings(_results(study)))
    assert "lowest row on 10°5cm is A0 with 25.0" in text and "5°5cm A0 with 9.0" in text
    assert "highest on 10°5cm is D0 with 31.0" in text
    assert "IoU50 A0 50.0 → 20.0" in text and "IoU50 D0 60.0 → 30.0" in text
    # D0 keeps 0.5 of its clean score, A0 0.4: slower on every metric.
    assert f"D0 keeps a larger fraction of its clean score than A0 on 6 of {len(study.OUTLIER_METRICS)}" in text
    assert "D0 IoU50 12.3 with the exported default keep-sets" in text and "10°5cm 32.1 against 31.0 ± 0.5" in text
    assert "IoU75 peaks at k = 10 here (34.0) and at k = 10 in the paper" in text
    assert "| IoU75 | 1 | 0 (none) | 0 | 0 | D0 34.0 > A0 30.0 | D0 74.7 > A0 64.4 |" in text


def test_report_is_generated_from_the_committed_json(study):
    """docs/results-synthetic.md is exactly what the script writes from the JSON beside it."""
    docs = study.ROOT / "docs" / "results-synthetic.md"
    results = json.loads(docs.with_suffix(".json").read_text())
    assert study.write_docs(results, docs) == docs.read_text()


def test_hand_written_notes_carry_no_measured_numbers(study):
    """Measured numbers live in the JSON and the generated part; the notes only interpret them."""
    notes = (study.ROOT / "docs" / "results-synthetic.notes.md").read_text()
    assert re.findall(r"\d+\.\d+|\d+ ?%|± ?\d", notes) == []


def test_training_seed_spread_widens_the_noise_margin(study):
    results = _results(study)
    results["replicates"] = {"A0": _row(study, 33.0, **{"10°5cm": 25.0, "5°5cm": 9.0})}  # IoU75 30 → 33
    spread = study.training_spread(results)
    assert spread["rows"] == ["A0"] and spread["by_metric"]["IoU75"] == 3.0 and spread["by_metric"]["IoU25"] == 0.0
    # D0 34 vs A0 30 on IoU75: beyond the evaluation std (0.5) and the training spread (3.0)...
    assert study.paper_order_pairs(results["rows"], "IoU75", margin=3.0)["agree"] == [("D0", "A0")]
    # ...but not beyond a spread of 5.
    assert study.paper_order_pairs(results["rows"], "IoU75", margin=5.0)["within_noise"] == [("D0", "A0")]
    text = "\n".join(study.findings(results))
    assert "| IoU75 | 1 | 0 (none) | 0 | 0 | 3.0 | 1 | 0 |" in text
    assert study.training_spread(_results(study)) is None
