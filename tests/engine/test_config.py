import dataclasses
from pathlib import Path

import pytest
import yaml

from hspose import HSPoseConfig
from hspose.config import config_to_dict, load_config, model_config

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


def _flat(mapping: dict, prefix: str = "") -> dict:
    """{"train.steps": 5, "model.encoder_channels": [...]}: nested mappings flattened to dotted keys."""
    out = {}
    for key, value in mapping.items():
        if isinstance(value, dict) and value:
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _same(loaded, written) -> bool:
    if isinstance(written, (list, tuple)):
        return isinstance(loaded, (list, tuple)) and list(loaded) == list(written)
    if isinstance(written, bool) or isinstance(loaded, bool):
        return loaded is written
    return loaded == written and type(loaded) is (float if isinstance(loaded, float) else type(written))


def test_the_shipped_configs_are_found():
    assert {"synthetic_demo.yaml", "real275_D0.yaml", "camera25.yaml"} <= {p.name for p in CONFIGS}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    """What the file says is what is loaded, every other key keeps its default, and the network
    is the file's preset with the file's model fields on top."""
    config = load_config(path)
    written = _flat(yaml.safe_load(path.read_text()))
    loaded = _flat(config_to_dict(config))
    defaults = _flat(config_to_dict(load_config(None)))
    assert written, path
    for key, value in written.items():
        assert key in loaded, f"{path.name}: {key} was not loaded"
        assert _same(loaded[key], value), f"{path.name}: {key} = {value!r} loaded as {loaded[key]!r}"
    for key, value in loaded.items():
        if key not in written and not key.startswith("model."):
            assert key in defaults and _same(value, defaults[key]), f"{path.name}: {key} = {value!r} is no default"
    section = dict(yaml.safe_load(path.read_text()).get("model", {}))
    preset = section.pop("preset", "D0")
    network = model_config(config)
    expected = HSPoseConfig.preset(preset)
    for field in dataclasses.fields(HSPoseConfig):
        want = section.get(field.name, getattr(expected, field.name))
        got = getattr(network, field.name)
        assert (list(got) if isinstance(got, tuple) else got) == (list(want) if isinstance(want, tuple) else want), (
            f"{path.name}: model {field.name} = {got!r}, the file and preset {preset} give {want!r}")


def test_missing_and_invalid_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: [unclosed")
    with pytest.raises(ValueError, match="invalid YAML"):
        load_config(bad)


@pytest.mark.parametrize("override,match", [
    (["train.batch_size=-4"], r"train.batch_size=-4: must be >= 2"),
    (["train.steps=0"], r"train.steps=0: must be >= 1"),
    (["optim.lr=0"], r"optim.lr=0.0: must be > 0.0"),
    (["optim.betas=[0.95, 1.5]"], r"optim.betas=\[0.95, 1.5\]: must be >= 0.0 and <= 0.9999"),
    (["augment.p_box=1.5"], r"augment.p_box=1.5: must be >= 0.0 and <= 1.0"),
    (["data.camera_fraction=-0.1"], r"data.camera_fraction=-0.1"),
    (["data.workers=-1"], r"data.workers=-1: must be >= 0"),
    (["data.sources=[Real, Kitchen]"], r"data.sources=\['Real', 'Kitchen'\]: must be 'Real' or 'CAMERA'"),
    (["train.amp=fp32"], r"train.amp='fp32': must be 'bf16' or 'fp16'"),
    (["train.threads=0"], r"train.threads=0: must be >= 1"),
    (["eval.curve_every=-5"], r"eval.curve_every=-5: must be >= 0"),
])
def test_out_of_range_values_name_the_key(override, match):
    with pytest.raises(ValueError, match=match):
        load_config(None, override)


def test_in_range_edges_are_accepted():
    config = load_config(None, ["train.batch_size=2", "augment.p_box=0", "augment.p_pose=1", "train.amp=null",
                                "train.threads=null", "data.camera_fraction=1"])
    assert config.train.batch_size == 2 and config.augment.p_pose == 1.0 and config.train.amp is None
