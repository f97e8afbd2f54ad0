"""Soak: long runs of ``predict --stream`` and ``train`` must neither leak memory nor slow down.

    python benchmarks/soak.py                          # 2,000 stream frames, 3,000 demo steps
    python benchmarks/soak.py --frames 200 --steps 150 --plot soak-short.png   # a short check

1. ``hspose predict --stream`` over ``--frames`` frames (synthetic test frames repeated) with a
   fixed-mask detector (this file's :class:`FixedMasks`: the same masks every frame, so the work
   per frame is constant) and the full D0 network (untrained weights: the cost is the same);
2. ``hspose train`` of ``configs/synthetic_demo.yaml`` over ``--steps`` steps on a small synthetic set.

Each command runs as a child process; its resident memory (VmRSS of the process and of its
DataLoader workers, from /proc) is sampled every ``--every`` seconds, its progress from its
output (stream lines, ``metrics.jsonl`` steps). After the warm-up (the first ``--warmup`` of the
run) the check is: memory grows by at most 5 % (median of the last tenth against the first tenth
after warm-up) and the throughput of every tenth stays within 10 % of the median tenth. The plot
(memory and throughput against time, both runs) goes to ``--plot`` (default docs/images/soak.png)
and the numbers to stdout, with the machine. Exit status 1 when a check fails.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from speed_common import cpu_model, load_average  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MASKS_ENV = "HSPOSE_SOAK_MASKS"


class FixedMasks:
    """A detector that returns the masks saved in ``$HSPOSE_SOAK_MASKS`` (an .npz) for every frame."""

    def __init__(self):
        from hspose.detect import Detections

        data = np.load(os.environ[MASKS_ENV], allow_pickle=False)
        self.detections = Detections(data["masks"].astype(bool), [str(c) for c in data["categories"]],
                                     np.ones(len(data["masks"]), np.float32))

    def __call__(self, color):
        return self.detections


def _rss_kib(pid: int) -> int:
    """VmRSS of ``pid`` and of its children (DataLoader workers), KiB; 0 once it is gone."""
    total = 0
    for p in [pid, *_children(pid)]:
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            continue
    return total


def _cpu_seconds(pid: int, seen: dict[int, float]) -> float:
    """User + system CPU time of ``pid`` and of every child seen so far (DataLoader workers), seconds.

    ``seen`` keeps each process's last reading, so a worker that exits still counts what it used
    (summing only the living ones would make the total drop when a worker ends).
    """
    ticks = os.sysconf("SC_CLK_TCK")
    for p in [pid, *_children(pid)]:
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        seen[p] = (int(fields[11]) + int(fields[12])) / ticks  # utime, stime (fields 14 and 15 of stat)
    return sum(seen.values())


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _watch(command: list[str], progress, every: float, env: dict, log_path: Path) -> dict:
    """Run ``command``, sampling (seconds, RSS MiB, CPU seconds, progress count) until it exits."""
    samples = []
    with open(log_path, "w") as log:
        proc = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
        start = time.perf_counter()
        cpu_seen: dict[int, float] = {}
        while proc.poll() is None:
            samples.append((time.perf_counter() - start, _rss_kib(proc.pid) / 1024, _cpu_seconds(proc.pid, cpu_seen),
                            progress()))
            time.sleep(every)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(command[:4])}… failed with {proc.returncode}; see {log_path}")
    return {"seconds": [s[0] for s in samples], "rss_mib": [s[1] for s in samples],
            "cpu_seconds": [s[2] for s in samples], "count": [s[3] for s in samples]}


def _line_count(path: Path) -> int:
    try:
        with open(path, "rb") as handle:
            return sum(chunk.count(b"\n") for chunk in iter(lambda: handle.read(1 << 16), b""))
    except OSError:
        return 0


def _last_step(path: Path) -> int:
    try:
        lines = path.read_text().splitlines()
        return int(json.loads(lines[-1])["step"]) if lines else 0
    except (OSError, ValueError, KeyError):
        return 0


def analyse(run: dict, warmup: float) -> dict:
    """Memory growth and throughput spread after the warm-up (see the module docstring)."""
    t, rss, cpu, count = (np.asarray(run[k], float) for k in ("seconds", "rss_mib", "cpu_seconds", "count"))
    started = count > 0
    t, rss, cpu, count = t[started], rss[started], cpu[started], count[started]
    if len(t) < 20:
        raise SystemExit("too few samples after start-up: run longer or sample more often (--every)")
    done = count[-1]
    keep = count >= warmup * done
    t, rss, cpu, count = t[keep], rss[keep], cpu[keep], count[keep]
    tenths = np.array_split(np.arange(len(t)), 10)
    first, last = np.median(rss[tenths[0]]), np.median(rss[tenths[-1]])
    rates = [(count[i[-1]] - count[i[0]]) / max(t[i[-1]] - t[i[0]], 1e-9) for i in tenths if len(i) > 1]
    median_rate = float(np.median(rates))
    spread = float(max(abs(r - median_rate) for r in rates) / median_rate) if median_rate > 0 else float("inf")
    # Work per CPU second, beside the wall-clock rate: on a shared machine a neighbour's load moves
    # the wall rate, while a slow-down of the program itself (a growing list, a leak) moves both.
    cpu_rates = [(count[i[-1]] - count[i[0]]) / max(cpu[i[-1]] - cpu[i[0]], 1e-9) for i in tenths if len(i) > 1]
    cpu_median = float(np.median(cpu_rates))
    cpu_spread = float(max(abs(r - cpu_median) for r in cpu_rates) / cpu_median) if cpu_median > 0 else float("inf")
    return {"rss_first_mib": float(first), "rss_last_mib": float(last), "rss_growth": float(last / first - 1),
            "rate_median": median_rate, "rate_spread": spread, "rates": [float(r) for r in rates],
            "cpu_rate_median": cpu_median, "cpu_rate_spread": cpu_spread,
            "memory_ok": bool(last / first - 1 <= 0.05), "throughput_ok": bool(spread <= 0.10)}


def _prepare_data(work: Path, train_frames: int, test_frames: int) -> Path:
    from hspose.prepare import prepare
    from hspose.synth import generate_dataset

    root = work / "data"
    generate_dataset(root, train_frames, test_frames, seed=5, workers=1, progress=False)
    prepare(root, progress=False)
    return root


def _stream_folder(root: Path, work: Path, frames: int) -> tuple[Path, Path]:
    """``frames`` colour/depth pairs (the synthetic test frames, repeated as links) and the masks file."""
    from hspose.categories import CATEGORY_NAMES, from_nocs_class_id
    from hspose.data.nocs import read_label, read_mask

    sources = sorted((root / "Real" / "test").rglob("*_depth.png"))
    folder = work / "stream"
    folder.mkdir()
    for i in range(frames):
        depth = sources[i % len(sources)]
        prefix = str(depth)[: -len("_depth.png")]
        os.symlink(depth, folder / f"{i:05d}_depth.png")
        os.symlink(f"{prefix}_color.png", folder / f"{i:05d}_color.png")
    shutil.copy(root / "intrinsics.json", folder / "intrinsics.json")
    # one frame's instances, as a detector would give them, for every frame
    prefix = str(sources[0])[: -len("_depth.png")]
    ids, label = read_mask(f"{prefix}_mask.png"), read_label(f"{prefix}_label.pkl")
    masks = np.stack([ids == i for i in label["instance_ids"]])
    categories = [CATEGORY_NAMES[from_nocs_class_id(c)] for c in label["class_ids"]]
    np.savez(work / "masks.npz", masks=masks, categories=np.asarray(categories))
    return folder, work / "masks.npz"


def _checkpoint(work: Path) -> Path:
    from hspose.checkpoint import save_checkpoint
    from hspose.model.hspose import HSPose, HSPoseConfig

    model = HSPose(HSPoseConfig.preset("D0"))
    return save_checkpoint(work / "d0.pt", {"model_config": model.config.to_dict(), "model": model.state_dict()})


def _plot(runs: dict, results: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(2, 2, figsize=(11, 6), sharex="col")
    for column, (name, run) in enumerate(runs.items()):
        t, rss, count = (np.asarray(run[k], float) for k in ("seconds", "rss_mib", "count"))
        axes[0, column].plot(t, rss)
        axes[0, column].set_title(f"{name}: memory grows {results[name]['rss_growth'] * 100:+.1f} % after warm-up")
        axes[0, column].set_ylabel("resident memory (MiB)")
        window = max(len(t) // 50, 2)
        rate = (count[window:] - count[:-window]) / (t[window:] - t[:-window])
        axes[1, column].plot(t[window:], rate)
        axes[1, column].set_ylabel(f"{'frames' if name == 'stream' else 'steps'}/s")
        axes[1, column].set_xlabel("seconds")
        axes[1, column].set_title(f"throughput: tenths within {results[name]['rate_spread'] * 100:.1f} % of the median")
    figure.suptitle(title, fontsize=9)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2000, help="stream frames (default 2000)")
    parser.add_argument("--steps", type=int, default=3000, help="training steps (default 3000)")
    parser.add_argument("--every", type=float, default=0.5, help="sampling period, seconds")
    parser.add_argument("--warmup", type=float, default=0.2, help="fraction of each run treated as warm-up")
    parser.add_argument("--plot", type=Path, default=ROOT / "docs" / "images" / "soak.png")
    parser.add_argument("--json", type=Path, default=None, help="also write the samples and results here")
    args = parser.parse_args()

    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "PYTHONPATH": str(ROOT / "src")}
    python = [sys.executable, "-m", "hspose.cli"]
    load_before = load_average()
    with tempfile.TemporaryDirectory(prefix="hspose-soak-") as tmp:
        work = Path(tmp)
        root = _prepare_data(work, train_frames=40, test_frames=10)
        folder, masks = _stream_folder(root, work, args.frames)
        checkpoint = _checkpoint(work)
        out = work / "stream.jsonl"
        runs = {"stream": _watch(
            [*python, "predict", "--stream", str(folder), "--checkpoint", str(checkpoint), "--detector",
             f"{Path(__file__).resolve()}:FixedMasks", "--out", str(out)],
            lambda: _line_count(out), args.every, {**env, MASKS_ENV: str(masks)}, work / "stream.log")}
        run_dir = work / "train"
        runs["train"] = _watch(
            [*python, "train", str(ROOT / "configs" / "synthetic_demo.yaml"), "--set", f"data.root={root}",
             "--set", f"train.out_dir={run_dir}", "--set", f"train.steps={args.steps}", "--set", "train.log_every=1",
             "--set", f"train.checkpoint_every={max(args.steps // 5, 1)}", "--set", "eval.every=0", "--set",
             "eval.curve_every=0", "--set", "train.tensorboard=false", "--set", "train.precise_bn_batches=0"],
            lambda: _last_step(run_dir / "metrics.jsonl"), args.every, env, work / "train.log")
    results = {name: analyse(run, args.warmup) for name, run in runs.items()}
    machine = f"{cpu_model()}, {os.cpu_count()} CPUs, load average before {load_before}, after {load_average()}"
    title = (f"benchmarks/soak.py: predict --stream {args.frames} frames (D0, fixed masks), train {args.steps} demo "
             f"steps; {machine}")
    for name, r in results.items():
        unit = "frames/s" if name == "stream" else "steps/s"
        print(f"{name}: memory {r['rss_first_mib']:.0f} -> {r['rss_last_mib']:.0f} MiB "
              f"({r['rss_growth'] * 100:+.1f} %, {'ok' if r['memory_ok'] else 'over 5 %'}); "
              f"{r['rate_median']:.2f} {unit}, tenths within "
              f"{r['rate_spread'] * 100:.1f} % ({'ok' if r['throughput_ok'] else 'over 10 %'}); "
              f"{r['cpu_rate_median']:.3f} {unit.split('/')[0]} per CPU second, tenths within "
              f"{r['cpu_rate_spread'] * 100:.1f} %")
    print(title)
    _plot(runs, results, args.plot, title)
    print(f"plot: {args.plot}")
    if args.json:
        args.json.write_text(json.dumps({"runs": runs, "results": results, "machine": machine}) + "\n")
    return 0 if all(r["memory_ok"] and r["throughput_ok"] for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
