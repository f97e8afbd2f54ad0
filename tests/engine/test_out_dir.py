"""`train` never overwrites an earlier run, and a bad data root writes nothing."""

import pytest
from engine_helpers import tiny_overrides

from hspose.cli import main
from hspose.config import load_config
from hspose.engine.train import train


def _snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_non_empty_out_dir_is_refused_and_untouched(synthetic_root, tmp_path):
    out = tmp_path / "run"
    train(load_config(None, tiny_overrides(synthetic_root, out, 2)))
    before = _snapshot(out)
    with pytest.raises(ValueError, match=r"already holds a run .*--resume.*--force"):
        train(load_config(None, tiny_overrides(synthetic_root, out, 2)))
    assert _snapshot(out) == before


def test_force_moves_the_earlier_run_aside(synthetic_root, tmp_path):
    out = tmp_path / "run"
    train(load_config(None, tiny_overrides(synthetic_root, out, 2)))
    before = _snapshot(out)
    train(load_config(None, tiny_overrides(synthetic_root, out, 2)), force=True)
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("run.previous-")]
    assert len(aside) == 1 and _snapshot(aside[0]) == before
    assert (out / "checkpoints" / "step_0000002.pt").is_file()


def test_bad_data_root_writes_nothing(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.yaml").write_text("old\n")
    empty = tmp_path / "empty.yaml"
    empty.write_text("{}\n")
    args = ["train", str(empty), "--set", f"data.root={tmp_path / 'no_such_root'}", "--set",
            f"train.out_dir={out}", "--resume"]
    assert main(args) == 2
    assert _snapshot(out) == {out.joinpath("config.yaml").relative_to(out): b"old\n"}
    fresh = tmp_path / "fresh"
    assert main(["train", str(empty), "--set", f"data.root={tmp_path / 'no_such_root'}", "--set",
                 f"train.out_dir={fresh}"]) == 2
    assert not fresh.exists()
