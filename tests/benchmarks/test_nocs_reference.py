"""The NOCS reference loader of the metric benchmark: it refuses a non-checkout by name, and stands in
only for imports that fail, with stand-ins that raise when used."""

import sys

import pytest
from benchmark_scripts import load_benchmark_script

# A checkout's shape: utils.py imports a package that is not installed and the checkout's aligning.py.
FAKE_UTILS = """
import numpy as np
import hspose_absent_package_for_the_loader_test as absent
from aligning import estimateSimilarityTransform

def compute_degree_cm_mAP(final_results, synset_names, log_dir):
    return np.zeros(1), np.zeros(1)

def use_the_absent_package():
    return absent.anything()
"""


@pytest.fixture
def nocs_reference(monkeypatch):
    """A fresh copy of the loader; whatever it puts into sys.modules is taken out afterwards."""
    before = set(sys.modules)
    module = load_benchmark_script("nocs_reference")
    # Only a package that is surely absent: real packages stay out of this test's sys.modules.
    monkeypatch.setattr(module, "_PACKAGES", {"hspose_absent_package_for_the_loader_test": ("imported_name",)})
    monkeypatch.setenv("MPLBACKEND", "Agg")
    yield module
    for name in set(sys.modules) - before:
        del sys.modules[name]


def test_missing_folder_is_named(nocs_reference, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no-such-checkout.*no such folder.*NOCS_CVPR2019 at dd58dbf"):
        nocs_reference.load_nocs_reference(tmp_path / "no-such-checkout")


def test_folder_without_the_reference_files_is_refused(nocs_reference, tmp_path):
    (tmp_path / "utils.py").write_text("raise AssertionError('imported')\n")
    with pytest.raises(ValueError, match=r"not a checkout of hughw19/NOCS_CVPR2019.*missing aligning.py"):
        nocs_reference.load_nocs_reference(tmp_path)
    (tmp_path / "aligning.py").write_text("")
    with pytest.raises(ValueError, match="utils.py has no compute_degree_cm_mAP"):
        nocs_reference.load_nocs_reference(tmp_path)
    assert not nocs_reference._loaded  # the checks come before any import


def test_failing_imports_get_stand_ins_that_raise_when_used(nocs_reference, tmp_path):
    (tmp_path / "utils.py").write_text(FAKE_UTILS)
    (tmp_path / "aligning.py").write_text("raise ImportError('needs cv2')\n")
    module = nocs_reference.load_nocs_reference(tmp_path)
    assert [a.tolist() for a in module.compute_degree_cm_mAP([], [], str(tmp_path))] == [[0.0], [0.0]]
    with pytest.raises(RuntimeError, match="hspose_absent_package_for_the_loader_test.anything is a stand-in"):
        module.use_the_absent_package()
    with pytest.raises(RuntimeError, match="hspose_absent_package_for_the_loader_test is a stand-in"):
        module.absent.imported_name()
    with pytest.raises(RuntimeError, match="aligning is a stand-in"):
        module.estimateSimilarityTransform(None, None)
    assert {"hspose_absent_package_for_the_loader_test", "aligning", "ICP"} <= set(nocs_reference.stand_ins())
    assert "numpy" not in nocs_reference.stand_ins()
    # Other libraries never see a stand-in: they are in sys.modules only while utils.py imports.
    assert not {"hspose_absent_package_for_the_loader_test", "aligning", "ICP"} & set(sys.modules)
    assert str(tmp_path) not in sys.path  # the checkout's folder is on the path only while it loads
    assert nocs_reference.load_nocs_reference(tmp_path) is module
    with pytest.raises(ValueError, match="already imported"):
        other = tmp_path / "other"
        other.mkdir()
        (other / "utils.py").write_text(FAKE_UTILS)
        (other / "aligning.py").write_text("")
        nocs_reference.load_nocs_reference(other)


def test_without_figures_draws_nothing_and_restores(nocs_reference, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    class Module:
        plt = "real pyplot"

    with nocs_reference.without_figures(Module):
        figure = Module.plt.figure()
        figure.savefig("never-written.png")
        Module.plt.subplot(111).plot([0, 1], [0, 1], label="mean")
    assert Module.plt == "real pyplot"
    assert not list(tmp_path.iterdir())
