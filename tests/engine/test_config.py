from pathlib import Path

import pytest

from hspose.config import load_config, model_config

CONFIGS = sorted((Path(__file__).parents[2] / "configs").glob("*.yaml"))


def test_defaults_and_overrides():
    config = load_config(None, ["train.steps=7", "model.preset=E0", "optim.lr=3e-4", "data.sources=[CAMERA, Real]"])
    assert config.train.steps == 7 and config.optim.lr == 3e-4 and config.data.sources == ["CAMERA", "Real"]
    assert model_config(config).num_neighbors == 20
    assert isinstance(load_config(None, ["optim.lr=1"]).optim.lr, float)


@pytest.mark.parametrize("override,match", [
    (["train.stepz=3"], r"unknown key\(s\) train.stepz; valid keys: .*steps"),
    (["bogus.x=1"], r"unknown key\(s\) bogus"),
    (["train.steps=many"], "train.steps must be int"),
    (["model.neighbours=3"], r"unknown key\(s\) model.neighbours"),
    (["model.preset=Z9"], "unknown preset"),
    (["loss.weights={rot: 1}"], "rot"),
    (["train.steps"], "not key=value"),
])
def test_bad_config_is_named(override, match):
    with pytest.raises((ValueError, TypeError), match=match):
        load_config(None, override)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    config = load_config(path)
    model_config(config)


def test_missing_and_invalid_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: [unclosed")
    with pytest.raises(ValueError, match="invalid YAML"):
        load_config(bad)
