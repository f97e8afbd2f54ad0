"""No process-wide change at import or construction; the command line and hspose.process make them."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from hspose.process import configure_process, prefer_passive_wait, torch_threads

# Frees and re-fills a 64 MiB block: above glibc's largest dynamic mmap threshold (32 MiB), so
# with the C library's defaults every allocation maps (and faults in) fresh pages; with the heap
# retention of hspose.allocator the second one reuses the first one's pages. A bytes object, as
# numpy asks the kernel for huge pages on large arrays (a few faults either way).
FAULT_PROBE = """
import resource
def refaults():
    for _ in range(2):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        block = b"1" * (64 << 20)
        del block
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
"""

LIBRARY_PROBE = FAULT_PROBE + """
import json, os, sys
import hspose
after_import = os.environ.get("OMP_WAIT_POLICY")
import torch
torch.set_num_threads(1)
from hspose import HSPose, HSPoseConfig, PoseEstimator
model = HSPose(HSPoseConfig.preset("D0", encoder_channels=(16, 16, 32, 32, 32), head_hidden=(32, 16, 16)))
estimator = PoseEstimator.from_model(model, threads=1)
if sys.argv[1] == "retain":
    from hspose.process import configure_process
    configure_process()
print(json.dumps({"after_import": after_import, "after_construction": os.environ.get("OMP_WAIT_POLICY"),
                  "threads": torch.get_num_threads(), "refaults": refaults()}))
"""

CLI_PROBE = FAULT_PROBE + """
import json, os, sys
from hspose.cli import main
code = main(["predict", "--depth", "missing.png", "--intrinsics", "real275", "--masks", "m.png",
             "--checkpoint", "missing.pt", "--out", sys.argv[1]])
print(json.dumps({"code": code, "policy": os.environ.get("OMP_WAIT_POLICY"), "refaults": refaults()}))
"""


def _run(probe, *argv, cwd=None):
    env = {key: value for key, value in os.environ.items() if key not in ("OMP_WAIT_POLICY", "HSPOSE_RETAIN_MEMORY")}
    out = subprocess.run([sys.executable, "-c", probe, *argv], capture_output=True, text=True, env=env, cwd=cwd)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_import_and_construction_leave_the_process_alone():
    untouched, retained = _run(LIBRARY_PROBE, "library"), _run(LIBRARY_PROBE, "retain")
    assert untouched["after_import"] is None and untouched["after_construction"] is None
    assert untouched["threads"] == 1  # the estimator's threads=1 applies during its forwards only
    assert untouched["refaults"] > 10_000  # 64 MiB of 4 KiB pages mapped afresh: the C library's defaults
    assert retained["refaults"] < untouched["refaults"] / 20  # the probe sees the retention when it is applied
    assert retained["after_construction"] == "PASSIVE"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_the_command_line_sets_the_wait_policy_and_the_heap(tmp_path):
    result = _run(CLI_PROBE, str(tmp_path / "poses.json"), cwd=tmp_path)
    assert result["code"] == 2  # the missing depth file, reported in one line
    assert result["policy"] == "PASSIVE"
    assert result["refaults"] < 1_000


def test_estimator_threads_apply_during_the_forward_only(scene_model):
    model, depth, masks, categories, K = scene_model
    seen = []
    handle = model.register_forward_pre_hook(lambda module, inputs: seen.append(torch.get_num_threads()))
    try:
        from hspose.inference import PoseEstimator

        before = torch.get_num_threads()
        estimator = PoseEstimator.from_model(model, threads=1)
        poses = estimator.estimate(depth, K, masks, categories)
        assert len(poses) == len(categories)
        assert seen == [1]
        assert torch.get_num_threads() == before
        PoseEstimator.from_model(model).estimate(depth, K, masks, categories)
        assert seen == [1, before]
    finally:
        handle.remove()


def test_torch_threads_restores_after_an_error():
    before = torch.get_num_threads()
    target = 1 if before != 1 else 2
    with pytest.raises(RuntimeError, match="inside"):
        with torch_threads(target):
            assert torch.get_num_threads() == target
            raise RuntimeError("inside")
    assert torch.get_num_threads() == before
    with torch_threads(None):
        assert torch.get_num_threads() == before


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_thread_counts_are_checked(bad):
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        with torch_threads(bad):
            pass
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        configure_process(threads=bad, retain_memory=False)


def test_prefer_passive_wait_keeps_a_users_choice(monkeypatch):
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    assert prefer_passive_wait() is False
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"
    monkeypatch.delenv("OMP_WAIT_POLICY")
    assert prefer_passive_wait() is False  # torch is already loaded in this process: too late for libgomp
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"


@pytest.fixture
def scene_model():
    from hspose import HSPose, HSPoseConfig
    from hspose.geometry.camera import REAL275

    torch.manual_seed(0)
    model = HSPose(HSPoseConfig.preset("D0", encoder_channels=(16, 16, 32, 32, 32), head_hidden=(32, 16, 16))).eval()
    K = REAL275.as_matrix()
    depth = np.zeros((120, 160), np.uint16)
    masks = np.zeros((2, 120, 160), bool)
    depth[20:60, 20:60], masks[0, 20:60, 20:60] = 700, True
    depth[60:110, 90:150], masks[1, 60:110, 90:150] = 800, True
    return model, depth, masks, ["mug", "bowl"], K
