"""Inference throughput of hspose against the official forward, side by side in one run.

    python benchmarks/bench_inference.py [--presets A0 D0 E0] [--batches 1 32] [--rounds 3] [--threads 2]
                                         [--device cpu|cuda] [--with-autograd-baseline] [--no-memory]

For each preset and batch: checks that both implementations give the same poses on the same
weights, then times them interleaved (official, hspose, official, …) and reports the median of
the rounds, objects/s and the ratio. Each implementation is timed in its own process, as its users
run it: the official forward with the C library's allocator defaults, hspose with the heap
retention of its entry points (``hspose.allocator``); a third process times hspose with the
defaults too, printed as its own column. The baseline is ``official_style.official_forward``, the
official inference computation re-implemented literally (see its docstring), run under
``torch.no_grad()`` as any user would run it; hspose runs under ``torch.inference_mode()``.
``--with-autograd-baseline`` adds the official evaluation script's own setting (autograd on) as a
separately labelled row. Peak memory of each forward is measured in a fresh process (the resident
high-water mark above the memory before the call; on a GPU, ``max_memory_allocated``). GFLOP/s
counts the matrix products of each forward (``torch.utils.flop_counter``), beside a large
``torch.mm`` at the same thread count. Only ratios from one run mean anything on a shared machine.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads libgomp

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from official_style import official_forward  # noqa: E402
from speed_common import (  # noqa: E402
    Worker,
    apply_allocator,
    count_flops,
    cuda_peak_mb,
    gemm_peak_gflops,
    interleaved_worker_medians,
    probe_peak_mb,
    rss_probe,
    serve,
)

from hspose import HSPose, HSPoseConfig  # noqa: E402

# official: the baseline under no_grad; official_autograd: the official evaluation script as shipped.
IMPLEMENTATIONS = ("official", "hspose", "official_autograd")


def make_inputs(batch, device="cpu", seed=0):
    g = torch.Generator().manual_seed(seed)
    points = torch.randn(batch, 1028, 3, generator=g) * torch.tensor([0.06, 0.1, 0.06]) + torch.tensor([0, 0, 0.8])
    return points.to(device), torch.randint(0, 6, (batch,), generator=g).to(device)


def runner(impl, model, points, category):
    def run():
        generator = torch.Generator().manual_seed(0)
        if impl == "hspose":
            with torch.inference_mode():
                return model(points, category, generator=generator)
        if impl == "official":
            with torch.no_grad():
                return official_forward(model, points, category, generator)
        return official_forward(model, points, category, generator)

    return run


def build(preset, device):
    torch.manual_seed(0)
    return HSPose(HSPoseConfig.preset(preset)).to(device).eval()


def _child_runner(args):
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    apply_allocator(args.allocator)
    model = build(args.presets[0], device)
    return runner(args.impl, model, *make_inputs(args.batches[0], device)), device


def probe_memory(args) -> None:
    """Child process: the peak memory of one forward of ``args.impl`` (printed on the last line)."""
    run, device = _child_runner(args)
    print(cuda_peak_mb(run, device) if device.type == "cuda" else rss_probe(run))


def _allocator(impl: str) -> str:
    """hspose runs with its entry points' heap retention, every official variant with glibc's defaults."""
    return "retain" if impl == "hspose" else "default"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["A0", "D0", "E0"])
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 32])
    parser.add_argument("--rounds", type=int, default=3, help="timed rounds per implementation (median)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--with-autograd-baseline", action="store_true",
                        help="also time the official forward with autograd on (its own row)")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory measurements")
    parser.add_argument("--json", help="also write the results here")
    parser.add_argument("--probe-memory", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--impl", default="hspose", choices=IMPLEMENTATIONS, help=argparse.SUPPRESS)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--allocator", default="default", choices=["default", "retain"], help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.probe_memory:
        return probe_memory(args)
    if args.worker:
        return serve(*_child_runner(args))
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    impls = IMPLEMENTATIONS if args.with_autograd_baseline else IMPLEMENTATIONS[:2]
    peak = gemm_peak_gflops(device)
    print(f"torch {torch.__version__}, device {device}, {args.threads} threads, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, median of {args.rounds} interleaved rounds")
    print(f"GEMM peak (4096² float32 torch.mm): {peak:.0f} GFLOP/s; baseline = official forward under no_grad")
    print("each implementation in its own process; 'default malloc': hspose without its heap retention")
    print(f"{'preset':6} {'batch':>5} {'baseline':18} {'base obj/s':>10} {'hspose obj/s':>12} {'speed-up':>8} "
          f"{'(default malloc)':>8} "
          f"{'base MB':>8} {'hspose MB':>9} {'base GFLOP/s':>12} {'hspose GFLOP/s':>14} {'max |ΔR|':>9}")
    rows = []
    for preset in args.presets:
        model = build(preset, device)
        for batch in args.batches:
            points, category = make_inputs(batch, device)
            runs = {impl: runner(impl, model, points, category) for impl in impls}
            ours, official = runs["hspose"](), runs["official"]()
            diff = float((ours.rotation - official["rotation"]).abs().max())
            # GPV-Pose (position kNN only) agrees tightly; HS-Pose's feature-space kNN can flip
            # near-tied neighbours at float rounding level (see tests/model/test_parity.py).
            limit = 1e-4 if preset == "A0" else 3e-2
            if diff > limit:
                raise SystemExit(f"{preset} batch {batch}: implementations disagree (max |ΔR| {diff:.2e})")
            flops = {impl: count_flops(run) for impl, run in runs.items()}
            common = ["--presets", preset, "--batches", str(batch), "--threads", str(args.threads),
                      "--device", args.device]
            variants = {impl: [*common, "--impl", impl, "--allocator", _allocator(impl)] for impl in impls}
            variants["hspose_default_malloc"] = [*common, "--impl", "hspose", "--allocator", "default"]
            times = interleaved_worker_medians({name: Worker(__file__, v) for name, v in variants.items()},
                                               args.rounds)
            mem = {}
            if not args.no_memory:
                mem = {impl: probe_peak_mb(__file__, variants[impl]) for impl in impls}
            for baseline in impls[:1] + impls[2:]:
                t_base, t_ours = times[baseline], times["hspose"]
                row = dict(preset=preset, batch=batch, device=str(device), threads=args.threads, baseline=baseline,
                           baseline_s=t_base, hspose_s=t_ours, speedup=t_base / t_ours,
                           baseline_objects_per_s=batch / t_base, hspose_objects_per_s=batch / t_ours,
                           baseline_peak_mb=mem.get(baseline), hspose_peak_mb=mem.get("hspose"),
                           baseline_gflops=flops[baseline] / t_base / 1e9, hspose_gflops=flops["hspose"] / t_ours / 1e9,
                           gemm_peak_gflops=peak, max_rotation_diff=diff,
                           hspose_default_malloc_s=times["hspose_default_malloc"],
                           speedup_default_malloc=t_base / times["hspose_default_malloc"])
                rows.append(row)
                label = "no_grad" if baseline == "official" else "autograd on (as shipped)"
                print(f"{preset:6} {batch:5d} {label:18} {batch / t_base:10.2f} {batch / t_ours:12.2f} "
                      f"{t_base / t_ours:7.2f}x {row['speedup_default_malloc']:7.2f}x "
                      f"{mem.get(baseline, float('nan')):8.0f} "
                      f"{mem.get('hspose', float('nan')):9.0f} {row['baseline_gflops']:12.1f} "
                      f"{row['hspose_gflops']:14.1f} {diff:9.1e}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return rows


if __name__ == "__main__":
    main()
