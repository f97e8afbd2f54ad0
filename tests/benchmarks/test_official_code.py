"""The official-code loader of the speed benchmarks refuses a folder that is not a checkout, by name."""

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parents[2] / "benchmarks" / "official_code.py"


@pytest.fixture(scope="module")
def official_code():
    spec = importlib.util.spec_from_file_location("official_code_under_test", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_missing_folder_is_named(official_code, tmp_path):
    missing = tmp_path / "no-such-checkout"
    with pytest.raises(FileNotFoundError, match=r"no-such-checkout.*no such folder.*HS-Pose at 8bfc2ff"):
        official_code.load_official(missing, "D0", training=False)


def test_folder_without_the_official_files_is_refused(official_code, tmp_path):
    (tmp_path / "network").mkdir()
    (tmp_path / "network" / "HSPose.py").write_text("")
    with pytest.raises(ValueError, match=r"not a checkout of Lynne-Zheng-Linfang/HS-Pose.*missing config/config.py"):
        official_code.load_official(tmp_path, "D0", training=False)
    # Nothing was imported from the folder: the check comes before any import.
    assert not official_code._loaded


def test_a_file_is_not_a_checkout(official_code, tmp_path):
    file = tmp_path / "HSPose.py"
    file.write_text("")
    with pytest.raises(FileNotFoundError, match="no such folder"):
        official_code.check_checkout(file)


def test_presets_the_official_code_cannot_build_are_refused(official_code, tmp_path):
    for name in official_code.REQUIRED_FILES:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("")
    with pytest.raises(ValueError, match="full model only.*got preset 'A0'"):
        official_code.load_official(tmp_path, "A0", training=False)
