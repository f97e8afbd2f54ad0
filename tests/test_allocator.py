"""hspose.allocator: freed large blocks stay mapped, so a second big tensor does not page-fault again."""

import subprocess
import sys

import pytest

import hspose.allocator as allocator

pytestmark = pytest.mark.slow  # two subprocesses of full-width D0 forwards

# Three D0 forwards at batch 8: the heads' (8·1028, 1024) activations (34 MB) are above glibc's
# largest dynamic mmap threshold (32 MiB), so by default every forward maps them afresh.
PROBE = """
import resource, sys, torch
if sys.argv[1] == "retain":
    from hspose.allocator import retain_freed_memory
    assert retain_freed_memory()
from hspose import HSPose, HSPoseConfig
torch.manual_seed(0)
model = HSPose(HSPoseConfig.preset("D0")).eval()
points, category = torch.randn(8, 1028, 3) * 0.05, torch.arange(8) % 6
for _ in range(3):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    with torch.inference_mode():
        model(points, category)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode):
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.split()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_second_large_tensor_reuses_the_freed_pages():
    default, retained = _faults("default"), _faults("retain")
    assert default > 20_000  # over 80 MB of 4 KiB pages faulted in again by the third forward
    assert retained < default / 20


def test_opt_out_by_environment(monkeypatch):
    monkeypatch.setattr(allocator, "_applied", False)
    monkeypatch.setenv("HSPOSE_RETAIN_MEMORY", "0")
    assert allocator.retain_freed_memory() is False
