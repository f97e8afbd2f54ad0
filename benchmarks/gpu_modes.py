"""Inference in three modes and the training step against the official code's, with launch counts.

    python benchmarks/gpu_modes.py [--device cuda|cpu] [--preset D0] [--batches 1 32] [--points 1028]
                                   [--rounds 20] [--modes eager compiled graph] [--train-batch 16]
                                   [--official-repo PATH] [--json FILE]

- Inference objects/s at each batch, synchronised, median of ``--rounds`` calls, in three modes:
  ``eager``; ``compiled`` (``torch.compile(fullgraph=True)``, inductor); ``graph`` (the eager
  forward captured once as a CUDA graph and replayed; CUDA only). The keep-sets of the two pooling
  layers are fixed inputs (``neighbors={"pool1_keep": …, "pool2_keep": …}``), as a captured or
  compiled graph takes every random draw; the outputs of each mode are checked against eager.
- Training steps/s at ``--train-batch`` in float32 and bfloat16 (autocast; the losses in float32):
  hspose's step and, with ``--official-repo``, the official code's ``forward(do_loss=True)`` +
  backward (``benchmarks/official_code.py``) on the same card, interleaved.
- Launches: CUDA kernels per inference forward and per training step (``torch.profiler``, CUDA
  activity), hspose and the official code. On CPU the top-level ATen operators are printed instead
  (``benchmarks/op_count.py`` explains the count).

On CPU the script runs the same code a GPU runs (native kernels off, accelerator rules on), so
its Python parts can be checked without a GPU; the graph mode needs CUDA and is skipped there.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads libgomp

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_train import synthetic_batch  # noqa: E402
from op_count import official_calls, on_path  # noqa: E402

from hspose import HSPose, HSPoseConfig  # noqa: E402
from hspose.losses.criterion import HSPoseCriterion  # noqa: E402
from hspose.ops.audit import count_operators  # noqa: E402
from hspose.structures import AuxOutput, PoseOutput, PoseSample  # noqa: E402

MODES = ("eager", "compiled", "graph")


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_seconds(call, device: torch.device, rounds: int) -> float:
    call()
    synchronize(device)
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        call()
        synchronize(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def launches(call, device: torch.device) -> int:
    """CUDA kernels of one call (after a warm-up); on CPU the top-level ATen operators."""
    call()
    synchronize(device)
    if device.type != "cuda":
        return count_operators(call)[0]
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        call()
        synchronize(device)
    return sum(1 for e in prof.events() if e.device_type == torch.autograd.DeviceType.CUDA)


def fixed_keep_sets(num_points: int, model: HSPose, device: torch.device) -> dict:
    g = torch.Generator().manual_seed(0)
    n1 = num_points // model.encoder.pool1.rate
    n2 = n1 // model.encoder.pool2.rate
    return {"pool1_keep": torch.randperm(num_points, generator=g)[:n1].to(device),
            "pool2_keep": torch.randperm(n1, generator=g)[:n2].to(device)}


def inference_modes(model, batch: PoseSample, keep: dict, device: torch.device, modes, rounds: int) -> dict:
    points, category = batch.points, batch.category

    def eager(p=points, c=category):
        return model(p, c, neighbors=keep).rotation

    calls = {"eager": eager}
    if "compiled" in modes:
        calls["compiled"] = torch.compile(eager, fullgraph=True)
    if "graph" in modes and device.type == "cuda":
        static_points, static_category = points.clone(), category.clone()
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):
            for _ in range(3):  # warm-up on a side stream, as capture requires
                eager(static_points, static_category)
        torch.cuda.current_stream().wait_stream(stream)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            static_rotation = eager(static_points, static_category)

        def replay():
            graph.replay()
            return static_rotation

        calls["graph"] = replay
    reference = eager()
    results = {}
    for name, call in calls.items():
        rotation = call()
        error = float((rotation.float() - reference.float()).abs().max())
        seconds = median_seconds(call, device, rounds)
        results[name] = dict(seconds=seconds, objects_per_s=points.shape[0] / seconds, max_rotation_error=error)
    return results


def _float(output: PoseOutput) -> PoseOutput:
    aux = None if output.aux is None else AuxOutput(*(t.float() for t in output.aux))
    return PoseOutput(*(t.float() for t in output[:-1]), aux=aux)


def hspose_step(model, batch: PoseSample, dtype: torch.dtype, device: torch.device):
    criterion = HSPoseCriterion()
    autocast = torch.autocast(device.type, dtype=dtype) if dtype != torch.float32 else contextlib.nullcontext()

    def step():
        model.train()
        model.zero_grad(set_to_none=True)
        with autocast:
            output = model(batch.points, batch.category, generator=torch.Generator().manual_seed(0))
        torch.stack(list(criterion(_float(output), batch).values())).sum().backward()

    return step


def official_step(make_step, batch: PoseSample, dtype: torch.dtype, device: torch.device):
    step = make_step(batch)
    if dtype == torch.float32:
        return step

    def autocast_step():
        with torch.autocast(device.type, dtype=dtype):
            step()

    return autocast_step


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--preset", default="D0")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 32])
    parser.add_argument("--points", type=int, default=1028)
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    parser.add_argument("--train-batch", type=int, default=16, help="0: no training timing")
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16"])
    parser.add_argument("--official-repo", help="a checkout of the official HS-Pose code: time and count it too")
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    torch.manual_seed(0)
    model = HSPose(HSPoseConfig.preset(args.preset)).to(device)
    official = None
    if args.official_repo:
        official = official_calls(args.official_repo, args.preset, model)
    path = contextlib.nullcontext() if device.type == "cuda" else on_path("accelerator")
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU (the GPU path's code)"
    print(f"torch {torch.__version__}, {name}, {args.preset}, {args.points} points, median of {args.rounds}")
    result = dict(device=name, preset=args.preset, points=args.points, inference=[], training=[])
    keep = fixed_keep_sets(args.points, model, device)
    unit = "kernels" if device.type == "cuda" else "top-level operators"
    with path:
        model.eval()
        for b in args.batches:
            batch = synthetic_batch(b, args.points, seed=1)
            batch = PoseSample(*(t.to(device) for t in batch))
            with torch.no_grad():
                modes = inference_modes(model, batch, keep, device, args.modes, args.rounds)
                count = launches(lambda b=batch: model(b.points, b.category, neighbors=keep), device)
                official_count = None
                if official is not None:
                    official_count = launches(official[1](batch), device)
            row = dict(batch=b, modes=modes, hspose_launches=count, official_launches=official_count)
            result["inference"].append(row)
            text = ", ".join(f"{m} {r['objects_per_s']:.1f} obj/s (Δrot {r['max_rotation_error']:.1e})"
                             for m, r in modes.items())
            print(f"inference batch {b}: {text}; {unit}: hspose {count}"
                  + ("" if official_count is None else f", official {official_count}"))
        if args.train_batch:
            batch = synthetic_batch(args.train_batch, args.points)
            batch = PoseSample(*(t.to(device) for t in batch))
            for dtype_name in args.dtypes:
                dtype = getattr(torch, dtype_name)
                ours = hspose_step(model, batch, dtype, device)
                row = dict(batch=args.train_batch, dtype=dtype_name,
                           hspose_steps_per_s=1 / median_seconds(ours, device, max(3, args.rounds // 4)),
                           hspose_launches=launches(ours, device))
                text = ""
                if official is not None:
                    theirs = official_step(official[0], batch, dtype, device)
                    try:
                        row["official_steps_per_s"] = 1 / median_seconds(theirs, device, max(3, args.rounds // 4))
                        row["official_launches"] = launches(theirs, device)
                        text = (f"; official {row['official_steps_per_s']:.2f} steps/s, "
                                f"{row['official_launches']} {unit}")
                    except RuntimeError as error:  # its loss code mixes dtypes under autocast (torch.cross)
                        row["official_error"] = str(error)
                        text = f"; official step fails: {error}"
                result["training"].append(row)
                print(f"training batch {args.train_batch} {dtype_name}: hspose {row['hspose_steps_per_s']:.2f} "
                      f"steps/s, {row['hspose_launches']} {unit}{text}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
