"""Frames per second of `hspose synth` for 640x480 frames with 5 objects (2 workers by default).

Usage: .venv/bin/python benchmarks/bench_synth.py [--frames 80] [--workers 2] [--repeat 1]
Prints the rate of the frame phase (instance pools and imports are made once, before timing), the rate of
one in-process worker for comparison, the CPU time spent per frame (all processes; unlike the
rate it hardly depends on what else the machine runs), the load average before and after, and the
peak resident memory of the processes.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _cpu_seconds() -> float:
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        usage = resource.getrusage(who)
        total += usage.ru_utime + usage.ru_stime
    return total


def main() -> None:
    from hspose.synth import generate_dataset

    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=80, help="frames per run (half train, half test)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=1, help="runs of each configuration")
    args = parser.parse_args()
    options = dict(min_objects=5, max_objects=5)
    root = tempfile.mkdtemp(prefix="bench_synth_")
    load_before = os.getloadavg()
    try:
        # One frame before timing: pools, lazy imports (the PNG encoder) and per-process caches, once.
        generate_dataset(os.path.join(root, "warm"), 1, 0, seed=0, workers=1, **options)
        rows = []
        for run in range(args.repeat):
            for workers in (args.workers, 1):
                out = os.path.join(root, f"w{workers}_{run}")
                half = args.frames // 2 if workers > 1 else max(2, args.frames // 8)
                cpu, start = _cpu_seconds(), time.perf_counter()
                generate_dataset(out, half, half, seed=0, workers=workers, **options)
                seconds = time.perf_counter() - start
                rows.append((workers, 2 * half, seconds, _cpu_seconds() - cpu))
                shutil.rmtree(out, ignore_errors=True)
        print(f"{'workers':>7} {'frames':>6} {'seconds':>8} {'frames/s':>9} {'cpu ms/frame':>13}")
        for workers, frames, seconds, cpu in rows:
            print(f"{workers:>7} {frames:>6} {seconds:>8.2f} {frames / seconds:>9.2f} {1000 * cpu / frames:>13.1f}")
        own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        print(f"peak RSS: main {own:.0f} MiB, largest worker {children:.0f} MiB")
        print(f"load average before {load_before}, after {os.getloadavg()}")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
