"""The study script's pure parts: the direction table and the row definitions."""

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parents[2] / "benchmarks" / "study_synthetic.py"


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("study_synthetic_under_test", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("ours,noise,paper,cell", [
    (2.0, 0.5, 3.0, "="), (-2.0, 0.5, -1.0, "="), (2.0, 0.5, -3.0, "≠"), (-2.0, 0.5, 1.0, "≠"),
    (2.0, 0.5, 0.0, "·"),   # the paper did not move: never "=" (issue 13)
    (-2.0, 0.5, 0.0, "·"), (0.3, 0.5, 3.0, "·"), (0.0, 0.0, 3.0, "·"), (0.5, 0.5, 3.0, "·"),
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
