"""One D0 training step and one inference forward with every host synchronisation an error.

    python benchmarks/sync_check.py [--device cuda|cpu] [--batch 16] [--points 1028] [--dtypes float32 bfloat16]

On CUDA the step runs under ``torch.cuda.set_sync_debug_mode("error")``, which raises at any
call that synchronises the stream with the host. On CPU it runs the same Python code as a GPU
(native kernels off, ``hspose.ops.accelerator.emulated``) under ``hspose.ops.audit.forbid_host_syncs``.
A warm-up step runs first, outside the check (first-call set-up such as cuBLAS handles may sync).
Exit status 0 when both are sync-free, 1 otherwise.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from bench_train import synthetic_batch  # noqa: E402
from gpu_modes import hspose_step  # noqa: E402

from hspose import HSPose, HSPoseConfig  # noqa: E402
from hspose.ops import accelerator, native  # noqa: E402
from hspose.ops.audit import HostSyncError, forbid_host_syncs  # noqa: E402
from hspose.structures import PoseSample  # noqa: E402


@contextlib.contextmanager
def sync_errors(device: torch.device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.set_sync_debug_mode("error")
        try:
            yield
        finally:
            torch.cuda.set_sync_debug_mode("default")
    else:
        with forbid_host_syncs():
            yield


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--points", type=int, default=1028)
    parser.add_argument("--preset", default="D0")
    parser.add_argument("--dtypes", nargs="+", default=["float32"], choices=["float32", "bfloat16"])
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    torch.manual_seed(0)
    model = HSPose(HSPoseConfig.preset(args.preset)).to(device)
    batch = PoseSample(*(t.to(device) for t in synthetic_batch(args.batch, args.points)))
    # No Generator on the device: the keep-sets come from a CPU generator and reach the device
    # without blocking.
    points, category = batch.points[:1], batch.category[:1]

    def infer():
        model.eval()
        with torch.inference_mode():
            return model(points, category, generator=torch.Generator().manual_seed(0))

    failures = 0
    with contextlib.ExitStack() as rules:
        if device.type != "cuda":
            rules.enter_context(native.disabled())
            rules.enter_context(accelerator.emulated())
        for dtype in args.dtypes:
            step = hspose_step(model, batch, getattr(torch, dtype), device)
            step(), infer()  # warm-up, outside the check
            for name, call in (("training step", step), ("inference forward (batch 1)", infer)):
                try:
                    with sync_errors(device):
                        call()
                    print(f"{name}: no host synchronisation ({device}, {args.preset}, {dtype})")
                except (HostSyncError, RuntimeError) as error:
                    failures += 1
                    print(f"{name}: SYNC ({dtype}): {error}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
