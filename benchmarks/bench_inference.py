"""Inference throughput of hspose vs the official forward, side by side in one run.

    python benchmarks/bench_inference.py [--presets A0 D0 E0] [--batches 1 32] [--rounds 3]

For each preset and batch: checks that both implementations give the same poses on the same weights,
then times them interleaved (official-style, ours, official-style, …) with 2 threads and reports the
median of the rounds, objects/s and the ratio; the peak memory of each forward (VmHWM above the
resident memory before it) is measured in a fresh subprocess. The baseline is ``official_style.py``:
the official inference computation re-implemented literally (see its docstring). Only ratios from
one run mean anything on a shared machine.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads libgomp

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from official_style import official_forward  # noqa: E402

from hspose import HSPose, HSPoseConfig  # noqa: E402


def make_inputs(batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    points = torch.randn(batch, 1028, 3, generator=g) * torch.tensor([0.06, 0.1, 0.06]) + torch.tensor([0, 0, 0.8])
    return points, torch.randint(0, 6, (batch,), generator=g)


def run_ours(model, points, category):
    with torch.inference_mode():
        return model(points, category, generator=torch.Generator().manual_seed(0))


def run_official(model, points, category):
    return official_forward(model, points, category, torch.Generator().manual_seed(0))


_MEMORY_PROBE = """
import sys, torch
sys.path.insert(0, {here!r})
torch.set_num_threads(2)
from bench_inference import HSPose, HSPoseConfig, make_inputs, {runner}

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1])

model = HSPose(HSPoseConfig.preset({preset!r})).eval()
points, category = make_inputs({batch})
# Linux keeps the parent's RSS high-water mark across fork/exec: reset it (clear_refs 5),
# so the peak below is this process's own.
open("/proc/self/clear_refs", "w").write("5")
before = status("VmRSS:")
{runner}(model, points, category)
print(status("VmHWM:") - before)
"""


def peak_memory_mb(preset, batch, impl):
    """Peak resident memory of one forward above the process's resident memory before it (MB)."""
    runner = "run_ours" if impl == "ours" else "run_official"
    code = _MEMORY_PROBE.format(here=str(Path(__file__).parent), runner=runner, preset=preset, batch=batch)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1]) / 1024


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["A0", "D0", "E0"])
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 32])
    parser.add_argument("--rounds", type=int, default=3, help="timed rounds per implementation (median)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = []
    print(f"torch {torch.__version__}, {args.threads} threads, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}")
    print(f"{'preset':6} {'batch':>5} {'official obj/s':>14} {'hspose obj/s':>12} {'speed-up':>8} "
          f"{'official MB':>11} {'hspose MB':>9} {'max |ΔR|':>9}")
    for preset in args.presets:
        model = HSPose(HSPoseConfig.preset(preset)).eval()
        for batch in args.batches:
            points, category = make_inputs(batch)
            ours, official = run_ours(model, points, category), run_official(model, points, category)
            diff = float((ours.rotation - official["rotation"].detach()).abs().max())
            # GPV-Pose (position kNN only) agrees tightly; HS-Pose's feature-space kNN can flip
            # near-tied neighbours at float rounding level (see tests/model/test_parity.py).
            limit = 1e-4 if preset == "A0" else 3e-2
            if diff > limit:
                raise SystemExit(f"{preset} batch {batch}: implementations disagree (max |ΔR| {diff:.2e})")
            times = {"official": [], "ours": []}
            for _ in range(args.rounds):
                for name, fn in (("official", run_official), ("ours", run_ours)):
                    start = time.perf_counter()
                    fn(model, points, category)
                    times[name].append(time.perf_counter() - start)
            t_off, t_ours = statistics.median(times["official"]), statistics.median(times["ours"])
            mem = {} if args.no_memory else {k: peak_memory_mb(preset, batch, k) for k in ("official", "ours")}
            row = dict(preset=preset, batch=batch, official_s=t_off, hspose_s=t_ours, speedup=t_off / t_ours,
                       official_objects_per_s=batch / t_off, hspose_objects_per_s=batch / t_ours,
                       official_peak_mb=mem.get("official"), hspose_peak_mb=mem.get("ours"), max_rotation_diff=diff)
            rows.append(row)
            print(f"{preset:6} {batch:5d} {batch / t_off:14.2f} {batch / t_ours:12.2f} {t_off / t_ours:7.2f}x "
                  f"{mem.get('official', float('nan')):11.0f} {mem.get('ours', float('nan')):9.0f} {diff:9.1e}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return rows


if __name__ == "__main__":
    main()
