"""Frames per second of `hspose synth` for 640x480 frames with 5 objects (2 workers by default).

Usage: .venv/bin/python benchmarks/bench_synth.py [--frames 80] [--workers 2]
Prints the rate of the frame phase (instance pools are built once, before timing), the rate of
one in-process worker for comparison, and the peak resident memory of the processes.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def main() -> None:
    from hspose.synth import generate_dataset

    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=80, help="frames per run (half train, half test)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    options = dict(min_objects=5, max_objects=5)
    root = tempfile.mkdtemp(prefix="bench_synth_")
    try:
        generate_dataset(os.path.join(root, "warm"), 0, 0, seed=0, workers=1, **options)  # pools, once
        rows = []
        for workers in (args.workers, 1):
            out = os.path.join(root, f"w{workers}")
            half = args.frames // 2 if workers > 1 else max(2, args.frames // 8)
            start = time.perf_counter()
            generate_dataset(out, half, half, seed=0, workers=workers, **options)
            seconds = time.perf_counter() - start
            rows.append((workers, 2 * half, seconds))
        print(f"{'workers':>7} {'frames':>6} {'seconds':>8} {'frames/s':>9}")
        for workers, frames, seconds in rows:
            print(f"{workers:>7} {frames:>6} {seconds:>8.2f} {frames / seconds:>9.2f}")
        own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        print(
            f"peak RSS: main {own:.0f} MiB, largest worker {children:.0f} MiB; load average {os.getloadavg()}"
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
