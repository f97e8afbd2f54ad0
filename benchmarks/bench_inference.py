"""Inference throughput of hspose against the official HS-Pose code, side by side in one run.

    python benchmarks/bench_inference.py --official-repo PATH [--presets D0 E0] [--batches 1 32]
        [--clouds recorded|depth|synthetic] [--data ROOT] [--rounds 3] [--threads 2]
        [--device cpu|cuda] [--with-autograd-baseline] [--no-memory] [--json FILE]

``--official-repo`` is a checkout of Lynne-Zheng-Linfang/HS-Pose at 8bfc2ff, kept outside this
repository (``benchmarks/official_code.py`` imports it). The baseline is what its evaluation
script runs per batch: the network's forward (``posenet``) and ``generate_RT``, under
``torch.no_grad()``; ``--with-autograd-baseline`` adds the script as shipped (autograd on) as its
own row. hspose runs ``HSPose.forward`` (pose assembly included) under ``torch.inference_mode()``.
Both load the same weights (the parity recipe's official state dict, converted for hspose).
Without ``--official-repo`` the baseline is ``official_style.official_forward``, a
re-implementation of the official cost structure, and every row says "re-implementation".

For each preset and batch: the two are first compared on the benchmark's own clouds, pooling the
same points (the official keep-sets, recorded, given to hspose): max |ΔR|, |Δt|, |Δs| with each
side's own neighbour search (float32 near-ties may order differently, and one flipped neighbour
moves every later layer), and with hspose taking the official neighbour sets, recorded (the rest of
the computation; must agree to 1e-3). Then each
implementation is timed in its own process under each allocator setting (glibc's defaults, and
the heap retention of ``hspose.allocator``), interleaved, median of the rounds; the GEMM peak (a
4096² float32 ``torch.mm``) is measured between rounds and printed beside the row. Peak memory of
one call is measured in a fresh process per implementation and allocator (the resident high-water
mark above the memory before the call; on a GPU ``max_memory_allocated``). GFLOP/s counts the
matrix products of each call (``torch.utils.flop_counter``). Only ratios from one run mean anything
on a shared machine.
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
from bench_clouds import CLOUDS, cloud_batch  # noqa: E402
from speed_common import (  # noqa: E402
    ALLOCATORS,
    Worker,
    apply_allocator,
    count_flops,
    cuda_peak_mb,
    gemm_peak_gflops,
    interleaved_worker_medians,
    load_average,
    machine_line,
    print_baseline_header,
    probe_peak_mb,
    rss_probe,
    serve,
)

# official: the baseline under no_grad; official_autograd: the official evaluation script as shipped.
IMPLEMENTATIONS = ("official", "hspose", "official_autograd")
SHARED_SEARCH_LIMIT = 1e-3  # same neighbour sets and keep-sets: only float rounding may differ


class Pair:
    """hspose and its baseline on the same weights: ``run(impl)`` → a closure timed by the workers."""

    def __init__(self, preset: str, device: torch.device, official_repo=None, need=("official", "hspose")):
        self.preset, self.device, self.official_repo = preset, device, official_repo
        from official_code import load_pair

        self.model, self.official = load_pair(official_repo, preset, training=False, device=device,
                                              with_official=any(impl.startswith("official") for impl in need))
        self.model = self.model.to(device).eval()

    @property
    def baseline_name(self) -> str:
        return "official code" if self.official_repo is not None else "re-implementation"

    def inputs(self, clouds: str, batch: int, root):
        sample = cloud_batch(clouds, batch, root)
        points, category = sample.points.to(self.device), sample.category.to(self.device)
        return points, category

    def baseline(self, points, category):
        """(rotation (B, 3, 3), translation (B, 3), size (B, 3)) of the baseline, in the caller's grad mode."""
        if self.official is not None:
            from official_code import symmetry_flags

            mean = self.model.mean_size[category]
            sym = symmetry_flags(self.model.symmetric[category])
            pred_rt, pred_s = self.official.infer(points, category, mean, sym)
            return pred_rt[:, :3, :3], pred_rt[:, :3, 3], pred_s
        from official_style import official_forward

        out = official_forward(self.model, points, category, torch.Generator().manual_seed(0))
        return out["rotation"], out["translation"], out["size"]

    def run(self, impl: str, points, category):
        def hspose():
            with torch.inference_mode():
                return self.model(points, category, generator=torch.Generator().manual_seed(0))

        def official():
            with torch.no_grad():
                return self.baseline(points, category)

        def official_autograd():
            return self.baseline(points, category)

        return {"hspose": hspose, "official": official, "official_autograd": official_autograd}[impl]

    def differences(self, points, category) -> dict[str, float]:
        """Max |ΔR|, |Δt|, |Δs| of hspose against the baseline on the same pooled points."""
        if self.official is None:
            # The re-implementation reads hspose's modules and draws the keep-sets from the same seed.
            with torch.no_grad():
                r, t, s = self.baseline(points, category)
                ours = self.model(points, category, generator=torch.Generator().manual_seed(0))
            return {"own": max(_max_diff(ours, r, t, s).values())}
        from official_code import record_keep_sets, record_neighbour_sets

        out = {}
        n1 = points.shape[1] // 4
        with torch.no_grad(), record_keep_sets() as keeps, record_neighbour_sets() as official_sets:
            r, t, s = self.baseline(points, category)
        kept = {"pool1_keep": keeps[0][:n1], "pool2_keep": keeps[1][: n1 // 4]}
        # own: each side searches its own neighbours; shared: hspose takes the official sets.
        for mode, injected in (("own", kept), ("shared", {**official_sets, **kept})):
            with torch.no_grad():
                ours = self.model(points, category, neighbors=injected)
            diff = _max_diff(ours, r, t, s)
            out[mode] = max(diff.values())
            out.update({f"{mode}_{k}": v for k, v in diff.items()})
        return out


def _max_diff(ours, rotation, translation, size) -> dict[str, float]:
    return {"R": float((ours.rotation - rotation).abs().max()),
            "t": float((ours.translation - translation).abs().max()),
            "s": float((ours.size - size).abs().max())}


def _child_runner(args):
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    apply_allocator(args.allocator)
    pair = Pair(args.presets[0], device, args.official_repo, need=(args.impl,))
    points, category = pair.inputs(args.clouds, args.batches[0], args.data)
    return pair.run(args.impl, points, category), device


def probe_memory(args) -> None:
    """Child process: the peak memory of one call of ``args.impl`` (printed on the last line)."""
    run, device = _child_runner(args)
    print(cuda_peak_mb(run, device) if device.type == "cuda" else rss_probe(run))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--official-repo", default=None,
                        help="checkout of Lynne-Zheng-Linfang/HS-Pose at 8bfc2ff (the real baseline); without "
                             "it the baseline is the re-implementation benchmarks/official_style.py")
    parser.add_argument("--presets", nargs="+", default=None, help="default: D0 E0 (A0 D0 E0 without a checkout)")
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 32])
    parser.add_argument("--clouds", default="recorded", choices=CLOUDS)
    parser.add_argument("--data", default=None, help="prepared synthetic root, for --clouds depth")
    parser.add_argument("--rounds", type=int, default=3, help="timed rounds per implementation (median)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--allocators", nargs="+", default=list(ALLOCATORS), choices=list(ALLOCATORS))
    parser.add_argument("--with-autograd-baseline", action="store_true",
                        help="also time the official call with autograd on (its own row)")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory measurements")
    parser.add_argument("--json", help="also write the results here")
    parser.add_argument("--op-count", action="store_true",
                        help="only print top-level operator counts (benchmarks/op_count.py) and exit")
    parser.add_argument("--probe-memory", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--impl", default="hspose", choices=IMPLEMENTATIONS, help=argparse.SUPPRESS)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--allocator", default="default", choices=list(ALLOCATORS), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.presets is None:
        args.presets = ["D0", "E0"] if args.official_repo else ["A0", "D0", "E0"]
    if args.official_repo is not None and not (args.probe_memory or args.worker):
        from official_code import check_checkout

        try:
            check_checkout(args.official_repo)
        except (FileNotFoundError, ValueError) as error:
            parser.error(str(error))
    if args.op_count:
        from op_count import print_op_counts

        return print_op_counts(args.presets, train_batch=0, infer_batches=args.batches,
                               official_repo=args.official_repo)
    if args.probe_memory:
        return probe_memory(args)
    if args.worker:
        return serve(*_child_runner(args))
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    impls = IMPLEMENTATIONS if args.with_autograd_baseline else IMPLEMENTATIONS[:2]
    print(machine_line(args.threads, device))
    print(f"torch {torch.__version__}, device {device}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, "
          f"clouds {args.clouds}, median of {args.rounds} interleaved rounds, each implementation and allocator "
          "in its own process")
    columns = print_baseline_header(args.official_repo, "network forward + generate_RT under no_grad",
                                    " under no_grad", args.allocators)
    print(f"{'preset':6} {'batch':>5} {'baseline':30}{columns} | {'GEMM':>5} "
          f"| {'GFLOP/s base/hspose':>19} | {'max Δ own/shared kNN':>20}")
    sub = "".join(f" | {'base s':>8} {'hspose s':>8} {'ratio':>7} {'base MB':>7} {'ours MB':>7}"
                  for _ in args.allocators)
    print(f"{'':6} {'':5} {'':30}{sub} |")
    rows = []
    for preset in args.presets:
        pair = Pair(preset, device, args.official_repo, need=impls)
        for batch in args.batches:
            points, category = pair.inputs(args.clouds, batch, args.data)
            diff = pair.differences(points, category)
            if diff.get("shared", 0.0) > SHARED_SEARCH_LIMIT:
                raise SystemExit(f"{preset} batch {batch}: with the same neighbour sets the implementations "
                                 f"disagree (max |Δ| {diff['shared']:.2e}): they do not compute the same function")
            # The re-implementation: GPV-Pose (position kNN only) agrees tightly; HS-Pose's feature-space
            # kNN can flip near-tied neighbours at float rounding level (see tests/model/test_parity.py).
            limit = 1e-4 if preset == "A0" else 3e-2
            if "shared" not in diff and diff["own"] > limit:
                raise SystemExit(f"{preset} batch {batch}: implementations disagree (max |Δ| {diff['own']:.2e})")
            runs = {impl: pair.run(impl, points, category) for impl in impls}
            flops = {impl: count_flops(run) for impl, run in runs.items()}
            common = ["--presets", preset, "--batches", str(batch), "--threads", str(args.threads),
                      "--device", args.device, "--clouds", args.clouds]
            if args.data:
                common += ["--data", args.data]
            if args.official_repo:
                common += ["--official-repo", args.official_repo]
            variants = {f"{impl}/{a}": [*common, "--impl", impl, "--allocator", a]
                        for a in args.allocators for impl in impls}
            times = interleaved_worker_medians({name: Worker(__file__, v) for name, v in variants.items()},
                                               args.rounds, between_rounds=lambda: gemm_peak_gflops(device))
            peak = times.pop("between_rounds")
            mem = {}
            if not args.no_memory:
                mem = {name: probe_peak_mb(__file__, v) for name, v in variants.items()}
            for baseline in impls[:1] + impls[2:]:
                label = pair.baseline_name + (" no_grad" if baseline == "official" else " autograd on")
                row = dict(preset=preset, batch=batch, clouds=args.clouds, device=str(device), threads=args.threads,
                           baseline=label, gemm_peak_gflops=peak, load_average=load_average(),
                           max_diff_own_knn=diff["own"], max_diff_shared_knn=diff.get("shared"),
                           baseline_gflops=flops[baseline] / times[f"{baseline}/{args.allocators[0]}"] / 1e9,
                           hspose_gflops=flops["hspose"] / times[f"hspose/{args.allocators[0]}"] / 1e9,
                           flops_baseline=flops[baseline], flops_hspose=flops["hspose"])
                cells = ""
                for a in args.allocators:
                    t_base, t_ours = times[f"{baseline}/{a}"], times[f"hspose/{a}"]
                    row[f"{a}_baseline_s"], row[f"{a}_hspose_s"], row[f"{a}_ratio"] = t_base, t_ours, t_base / t_ours
                    row[f"{a}_baseline_peak_mb"] = mem.get(f"{baseline}/{a}")
                    row[f"{a}_hspose_peak_mb"] = mem.get(f"hspose/{a}")
                    cells += (f" | {t_base:8.3f} {t_ours:8.3f} {t_base / t_ours:6.2f}x "
                              f"{mem.get(f'{baseline}/{a}', float('nan')):7.0f} "
                              f"{mem.get(f'hspose/{a}', float('nan')):7.0f}")
                rows.append(row)
                shared = f"{diff['shared']:.1e}" if "shared" in diff else "n/a"
                print(f"{preset:6} {batch:5d} {label:30}{cells} | {peak:5.0f} "
                      f"| {row['baseline_gflops']:9.1f}/{row['hspose_gflops']:<9.1f} "
                      f"| {diff['own']:9.1e}/{shared:<10}", flush=True)
    print(f"load average at the end: {load_average()}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return rows


if __name__ == "__main__":
    main()
