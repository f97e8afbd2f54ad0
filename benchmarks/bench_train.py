"""Training-step throughput of hspose against the official-cost training step, side by side in one run.

    python benchmarks/bench_train.py [--presets D0 E0] [--batch 16] [--rounds 3] [--threads 2]
                                     [--device cpu|cuda] [--dtype float32|bfloat16] [--no-memory]
                                     [--data runs/demo/data]

One step is what a training iteration costs before the optimiser: the train-mode forward with
the training heads (under ``torch.autocast`` with ``--dtype bfloat16``), every loss term of
``HSPoseCriterion`` summed in float32, and the backward. The
official-cost step is the same with the forward of ``official_style.official_train_forward``
(the official code's cost structure: 14 kNN searches, materialised (B, N, k, S·C) tensors, every
head at full resolution on the 1286-channel feature, BatchNorm on transposes) on the same weights,
batch and criterion. Before timing, both steps are run once from the same state and their losses
and gradients compared (Δloss, Δgrad: relative differences of the total loss and of the gradient
norm). With feature-space neighbours (D0, E0) they differ through near-tied neighbours that the
official float32 top-k and hspose's float64 ranking order differently; with position neighbours
only (A0) the gradients agree to a few 1e-3 in float32, and tests/model/test_gradients.py checks
hspose's gradients against a plain computation in float64. Timings are the median of interleaved
rounds, each implementation in its own process as its users run it (hspose with the heap retention
of its entry points, ``hspose.allocator``; the official step with the C library's defaults; hspose
with the defaults as a third column); peak memory is measured per step in a fresh process (the
resident high-water mark above the memory before the step; on a GPU, ``max_memory_allocated``).
GFLOP/s counts the matrix products of each step (``torch.utils.flop_counter``), printed beside a
large ``torch.mm`` at the same thread count.
With ``--data`` (a prepared synthetic root) it also times the DataLoader (2 workers).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads libgomp

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from official_style import official_train_forward  # noqa: E402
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
from hspose.losses.criterion import HSPoseCriterion  # noqa: E402
from hspose.structures import AuxOutput, PoseOutput, PoseSample  # noqa: E402

IMPLEMENTATIONS = ("official", "hspose")


def synthetic_batch(batch: int, num_points: int = 1028, seed: int = 0) -> PoseSample:
    """Box-shaped clouds with exact labels, every category and a symmetric class among them."""
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(batch, 3, 3, generator=g))
    rotation = q * torch.linalg.det(q).sign().view(-1, 1, 1)
    size = torch.rand(batch, 3, generator=g) * 0.2 + 0.05
    translation = torch.tensor([0.0, 0.0, 0.8]) + 0.1 * torch.randn(batch, 3, generator=g)
    local = (torch.rand(batch, num_points, 3, generator=g) - 0.5) * size.unsqueeze(1)
    points = local @ rotation.transpose(1, 2) + translation.unsqueeze(1)
    category = torch.arange(batch) % 6
    symmetry = torch.zeros(batch, 4)
    symmetry[category == 0, 0] = 1.0  # bottles: y-rotational symmetry
    return PoseSample(points, category, rotation, translation, size, size.clone(), symmetry,
                      local[:, :1024].clone())


def _to(sample: PoseSample, device: torch.device) -> PoseSample:
    return PoseSample(*(t.to(device) for t in sample))


def _float(output: PoseOutput) -> PoseOutput:
    aux = None if output.aux is None else AuxOutput(*(t.float() for t in output.aux))
    return PoseOutput(*(t.float() for t in output[:-1]), aux=aux)


def make_step(impl: str, model: HSPose, criterion: HSPoseCriterion, batch: PoseSample, dtype: torch.dtype):
    """A closure running one training step (zero grads, forward, criterion, backward); returns the loss."""
    device = batch.points.device
    autocast = (torch.autocast(device.type, dtype=dtype) if dtype != torch.float32
                else contextlib.nullcontext())

    def step():
        model.train()
        model.zero_grad(set_to_none=True)
        generator = torch.Generator().manual_seed(0)
        torch.manual_seed(0)  # dropout draws the same masks in both implementations
        with autocast:
            if impl == "official":
                output = official_train_forward(model, batch.points, batch.category, generator)
            else:
                output = model(batch.points, batch.category, generator=generator)
        # The losses in float32, outside autocast (mixed-precision practice; both steps alike).
        loss = torch.stack(list(criterion(_float(output), batch).values())).sum()
        loss.backward()
        return loss.detach()

    return step


def compare_steps(model: HSPose, steps: dict) -> tuple[float, float]:
    """(relative loss difference, relative gradient-norm difference) of the two steps from one state."""
    state = {k: v.clone() for k, v in model.state_dict().items()}
    results = {}
    for name, step in steps.items():
        model.load_state_dict(state)
        loss = step()
        grads = torch.cat([p.grad.flatten().float() for p in model.parameters() if p.grad is not None])
        results[name] = (float(loss), grads)
    model.load_state_dict(state)
    (loss_a, grad_a), (loss_b, grad_b) = results["official"], results["hspose"]
    return abs(loss_a - loss_b) / abs(loss_a), float((grad_a - grad_b).norm() / grad_a.norm())


def build(preset: str, batch: int, num_points: int, device: torch.device):
    torch.manual_seed(0)  # the same weights in every process
    model = HSPose(HSPoseConfig.preset(preset)).to(device).train()
    return model, HSPoseCriterion(), _to(synthetic_batch(batch, num_points), device)


def _child_step(args):
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    apply_allocator(args.allocator)
    model, criterion, batch = build(args.presets[0], args.batch, args.points, device)
    return make_step(args.impl, model, criterion, batch, getattr(torch, args.dtype)), device


def probe_memory(args) -> None:
    """Child process: the peak memory of one step of ``args.impl`` (printed on the last line)."""
    step, device = _child_step(args)
    print(cuda_peak_mb(step, device) if device.type == "cuda" else rss_probe(step))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["D0", "E0"])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--points", type=int, default=1028)
    parser.add_argument("--rounds", type=int, default=3, help="timed rounds per implementation (median)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"],
                        help="bfloat16: the forward under torch.autocast, the losses in float32")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory measurements")
    parser.add_argument("--data", default=None, help="prepared synthetic root: also time the DataLoader")
    parser.add_argument("--json", help="also write the results here")
    parser.add_argument("--probe-memory", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--impl", default="hspose", choices=IMPLEMENTATIONS, help=argparse.SUPPRESS)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--allocator", default="default", choices=["default", "retain"], help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.probe_memory:
        return probe_memory(args)
    if args.worker:
        return serve(*_child_step(args))
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    peak = gemm_peak_gflops(device)
    print(f"torch {torch.__version__}, device {device}, {args.dtype}, {args.threads} threads, batch {args.batch}, "
          f"{args.points} points, median of {args.rounds} interleaved rounds")
    print(f"GEMM peak (4096² float32 torch.mm): {peak:.0f} GFLOP/s")
    print("each implementation in its own process; '(default malloc)': hspose without its heap retention")
    print(f"{'preset':6} {'official s':>10} {'hspose s':>8} {'speed-up':>8} {'(default malloc)':>8} {'steps/s':>7} "
          f"{'official MB':>11} {'hspose MB':>9} {'mem ratio':>9} {'official GFLOP/s':>16} {'hspose GFLOP/s':>14} "
          f"{'Δloss':>8} {'Δgrad':>8}")
    rows = []
    for preset in args.presets:
        model, criterion, batch = build(preset, args.batch, args.points, device)
        steps = {impl: make_step(impl, model, criterion, batch, dtype) for impl in IMPLEMENTATIONS}
        loss_diff, grad_diff = compare_steps(model, steps)
        flops = {impl: count_flops(step) for impl, step in steps.items()}
        common = ["--presets", preset, "--batch", str(args.batch), "--points", str(args.points),
                  "--threads", str(args.threads), "--device", args.device, "--dtype", args.dtype]
        # Each as its users run it: hspose with its entry points' heap retention (hspose.allocator),
        # the official step with the C library's defaults; hspose with the defaults as a third column.
        variants = {"official": [*common, "--impl", "official", "--allocator", "default"],
                    "hspose": [*common, "--impl", "hspose", "--allocator", "retain"],
                    "hspose_default_malloc": [*common, "--impl", "hspose", "--allocator", "default"]}
        times = interleaved_worker_medians({name: Worker(__file__, v) for name, v in variants.items()}, args.rounds)
        mem = {}
        if not args.no_memory:
            mem = {impl: probe_peak_mb(__file__, variants[impl]) for impl in IMPLEMENTATIONS}
        t_off, t_ours = times["official"], times["hspose"]
        row = dict(preset=preset, batch=args.batch, device=str(device), dtype=args.dtype, threads=args.threads,
                   official_s=t_off, hspose_s=t_ours, speedup=t_off / t_ours, hspose_steps_per_s=1 / t_ours,
                   official_peak_mb=mem.get("official"), hspose_peak_mb=mem.get("hspose"),
                   official_gflops=flops["official"] / t_off / 1e9, hspose_gflops=flops["hspose"] / t_ours / 1e9,
                   gemm_peak_gflops=peak, loss_rel_diff=loss_diff, grad_rel_diff=grad_diff,
                   hspose_default_malloc_s=times["hspose_default_malloc"],
                   speedup_default_malloc=t_off / times["hspose_default_malloc"])
        rows.append(row)
        mem_ratio = row["hspose_peak_mb"] / row["official_peak_mb"] if mem else float("nan")
        print(f"{preset:6} {t_off:10.2f} {t_ours:8.2f} {t_off / t_ours:7.2f}x {row['speedup_default_malloc']:7.2f}x "
              f"{1 / t_ours:7.2f} "
              f"{mem.get('official', float('nan')):11.0f} {mem.get('hspose', float('nan')):9.0f} {mem_ratio:9.2f} "
              f"{row['official_gflops']:16.1f} {row['hspose_gflops']:14.1f} {loss_diff:8.1e} {grad_diff:8.1e}",
              flush=True)
    if args.data:
        time_loader(args)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return rows


def time_loader(args) -> None:
    from torch.utils.data import DataLoader

    from hspose.data.datasets import PoseDataset
    from hspose.engine.train import _collate

    dataset = PoseDataset(args.data, "Real", "train")
    loader = DataLoader(dataset, batch_size=args.batch, shuffle=True, num_workers=2, collate_fn=_collate,
                        generator=torch.Generator().manual_seed(0))
    iterator = iter(loader)
    next(iterator)
    start, count = time.perf_counter(), 0
    for _ in range(5):
        next(iterator)
        count += 1
    per_batch = (time.perf_counter() - start) / count
    print(f"data loader (2 workers): {per_batch:.3f} s per batch of {args.batch} "
          f"({args.batch / per_batch:.1f} samples/s)")


if __name__ == "__main__":
    main()
