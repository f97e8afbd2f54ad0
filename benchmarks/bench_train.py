"""Training-step throughput of hspose against the official HS-Pose code, side by side in one run.

    python benchmarks/bench_train.py --official-repo PATH [--presets D0] [--batch 16]
        [--clouds recorded|depth|synthetic] [--data ROOT] [--rounds 3] [--threads 2]
        [--device cpu|cuda] [--dtype float32|bfloat16] [--no-memory] [--loader-data ROOT] [--json FILE]

One step is what a training iteration costs before the optimiser. The official step, with
``--official-repo`` (a checkout of Lynne-Zheng-Linfang/HS-Pose at 8bfc2ff, imported by
``benchmarks/official_code.py``), is its own ``HSPose.forward(..., do_loss=True)`` (its in-forward
augmentation, the network with its training heads, its four loss modules with the ``PoseNet_only``
term lists) and the backward of the summed terms, as ``engine/train.py`` runs it: once with
anomaly detection on, as that script sets it at import ("as shipped"), and once without; both are
rows. The hspose step is what ``hspose.engine.train`` runs per batch: its ``Augmenter`` (the same
augmentation, outside the model), the train-mode forward with the training heads (under
``torch.autocast`` with ``--dtype bfloat16``), every ``HSPoseCriterion`` term summed in float32,
and the backward. Both load the same weights (the parity recipe's official state dict, converted
for hspose). Without ``--official-repo`` the baseline is ``official_style.official_train_forward``
(a re-implementation of the official cost structure, no augmentation on either side) with the
same criterion, and its rows say "re-implementation".

Before timing, both steps run once from the same state with augmentation and dropout off and the
same pooled points (the official keep-sets, recorded, given to hspose): Δloss and Δgrad are the
relative differences of the total loss and of the gradient (norm of the difference over the norm),
with each side's own neighbour search (float32 near-ties may order differently, and a flipped
neighbour moves every later layer) and with hspose taking the official neighbour sets, recorded
(the rest of the computation). Timings are the median of interleaved rounds, each implementation
in its own process under each allocator setting (glibc's defaults, and the heap retention of
``hspose.allocator``; one setting's processes at a time, interleaved among themselves), with the
GEMM peak (4096² float32 ``torch.mm``) measured between rounds (the lower of the settings' medians).
Peak memory is that of one step in a fresh process (the resident high-water mark above the memory
before the step; on a GPU ``max_memory_allocated``). GFLOP/s counts the matrix products of each
step (``torch.utils.flop_counter``). ``--loader-data`` also times the DataLoader (2 workers).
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
from bench_clouds import CLOUDS, box_batch, cloud_batch  # noqa: E402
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

from hspose.data.augment import Augmenter  # noqa: E402
from hspose.losses.criterion import HSPoseCriterion  # noqa: E402
from hspose.model.convert import convert_official_state_dict  # noqa: E402
from hspose.structures import AuxOutput, PoseOutput, PoseSample  # noqa: E402

# official: the official step without anomaly detection; official_anomaly: as engine/train.py sets it.
IMPLEMENTATIONS = ("official", "official_anomaly", "hspose")
SHARED_SEARCH_LIMITS = {"loss": 5e-3, "grad": 5e-2}  # same neighbour and keep-sets: rounding only


def synthetic_batch(batch: int, num_points: int = 1028, seed: int = 0) -> PoseSample:
    """Box-shaped clouds with exact labels (kept for callers of the former benchmark)."""
    return box_batch(batch, num_points, seed)


def _to(sample: PoseSample, device: torch.device) -> PoseSample:
    return PoseSample(*(t.to(device) for t in sample))


def _float(output: PoseOutput) -> PoseOutput:
    aux = None if output.aux is None else AuxOutput(*(t.float() for t in output.aux))
    return PoseOutput(*(t.float() for t in output[:-1]), aux=aux)


@contextlib.contextmanager
def _no_dropout(*modules):
    """Dropout off in ``modules`` within the block (both sides would draw different masks)."""
    saved = [(m, m.p) for root in modules for m in root.modules() if isinstance(m, torch.nn.Dropout)]
    for m, _ in saved:
        m.p = 0.0
    try:
        yield
    finally:
        for m, p in saved:
            m.p = p


class Pair:
    """hspose's training step and its baseline's on the same weights and batch."""

    def __init__(self, preset: str, batch: int, clouds: str, root, device: torch.device, dtype: torch.dtype,
                 official_repo=None, need=IMPLEMENTATIONS):
        self.preset, self.device, self.dtype, self.official_repo = preset, device, dtype, official_repo
        self.criterion = HSPoseCriterion()
        from official_code import load_pair, official_training_batch

        self.model, self.official = load_pair(official_repo, preset, training=True, device=device,
                                              with_official=any(impl.startswith("official") for impl in need))
        self.model = self.model.to(device).train()
        sample = cloud_batch(clouds, batch, root)
        # The size residual is taken against the network's own mean-size table on both sides.
        sample = sample._replace(mean_size=self.model.mean_size[sample.category])
        self.sample = _to(sample, device)
        self.augmenter = Augmenter() if official_repo is not None else None
        if official_repo is not None:
            self.official_batch = official_training_batch(self.sample, torch.Generator().manual_seed(0))

    @property
    def baseline_name(self) -> str:
        return "official code" if self.official_repo is not None else "re-implementation"

    def _hspose_loss(self, augment: bool, neighbors=None):
        sample = self.sample
        if augment and self.augmenter is not None:
            sample = self.augmenter(sample, torch.Generator(device=self.device).manual_seed(1))
        autocast = (torch.autocast(self.device.type, dtype=self.dtype) if self.dtype != torch.float32
                    else contextlib.nullcontext())
        with autocast:
            output = self.model(sample.points, sample.category, generator=torch.Generator().manual_seed(0),
                                neighbors=neighbors)
        # The losses in float32, outside autocast (mixed-precision practice).
        return torch.stack(list(self.criterion(_float(output), sample).values())).sum()

    def _baseline_loss(self):
        if self.official is not None:
            return self.official.training_loss(self.official_batch)[0]
        from official_style import official_train_forward

        output = official_train_forward(self.model, self.sample.points, self.sample.category,
                                        torch.Generator().manual_seed(0))
        return torch.stack(list(self.criterion(_float(output), self.sample).values())).sum()

    def step(self, impl: str):
        """A closure running one training step (zero grads, forward, losses, backward); returns the loss."""
        network = self.official.network if impl.startswith("official") and self.official else self.model

        def run():
            network.train()
            network.zero_grad(set_to_none=True)
            torch.manual_seed(0)  # dropout (and the official augmentation and pooling) draw the same each call
            loss = self._hspose_loss(augment=True) if impl == "hspose" else self._baseline_loss()
            loss.backward()
            return loss.detach()

        return run

    def _official_gradient(self) -> dict[str, torch.Tensor]:
        state = self.official.network.state_dict()
        grads = {k: p.grad for k, p in self.official.network.named_parameters() if p.grad is not None}
        return convert_official_state_dict({k: grads.get(k, v) for k, v in state.items()})

    def differences(self) -> dict[str, float]:
        """Δloss and Δgrad (relative) of one step of each from the same state (see the module docstring)."""
        if self.official is None:
            state = {k: v.clone() for k, v in self.model.state_dict().items()}
            results = {}
            for impl in ("official", "hspose"):
                self.model.load_state_dict(state)
                loss = self.step(impl)()
                results[impl] = (float(loss), self._gradient(self.model.named_parameters()))
            self.model.load_state_dict(state)
            return {"own_loss": _rel(*(r[0] for r in results.values())),
                    "own_grad": _grad_rel(results["official"][1], results["hspose"][1])}
        from official_code import record_keep_sets, record_neighbour_sets

        official_state = {k: v.clone() for k, v in self.official.network.state_dict().items()}
        ours_state = {k: v.clone() for k, v in self.model.state_dict().items()}
        out = {}
        self.official.set_augmentation(False)
        try:
            with _no_dropout(self.official.network, self.model):
                for mode in ("own", "shared"):
                    self.official.network.load_state_dict(official_state)
                    self.model.load_state_dict(ours_state)
                    self.official.network.zero_grad(set_to_none=True)
                    self.model.zero_grad(set_to_none=True)
                    with record_keep_sets() as keeps, record_neighbour_sets() as official_sets:
                        official_loss = self._baseline_loss()
                    official_loss.backward()
                    n1 = self.sample.points.shape[1] // 4
                    injected = {"pool1_keep": keeps[0][:n1], "pool2_keep": keeps[1][: n1 // 4]}
                    if mode == "shared":  # hspose takes the official neighbour sets, recorded
                        injected.update(official_sets)
                    loss = self._hspose_loss(augment=False, neighbors=injected)
                    loss.backward()
                    theirs = self._official_gradient()
                    ours = {k: p.grad for k, p in self.model.named_parameters() if p.grad is not None}
                    out[f"{mode}_loss"] = _rel(official_loss.item(), loss.item())
                    out[f"{mode}_grad"] = _grad_rel({k: theirs[k] for k in ours}, ours)
        finally:
            self.official.set_augmentation(True)
            self.official.network.load_state_dict(official_state)
            self.model.load_state_dict(ours_state)
        return out

    @staticmethod
    def _gradient(named) -> dict[str, torch.Tensor]:
        return {k: p.grad.clone() for k, p in named if p.grad is not None}


def _rel(a: float, b: float) -> float:
    return abs(a - b) / abs(a)


def _grad_rel(theirs: dict, ours: dict) -> float:
    a = torch.cat([theirs[k].flatten().float() for k in ours])
    b = torch.cat([ours[k].flatten().float() for k in ours])
    return float((a - b).norm() / a.norm())


def _child_step(args):
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    apply_allocator(args.allocator)
    if args.impl == "official_anomaly":
        torch.autograd.set_detect_anomaly(True)  # as the official engine/train.py sets it at import
    pair = Pair(args.presets[0], args.batch, args.clouds, args.data, device, getattr(torch, args.dtype),
                args.official_repo, need=(args.impl,))
    return pair.step(args.impl), device


def probe_memory(args) -> None:
    """Child process: the peak memory of one step of ``args.impl`` (printed on the last line)."""
    step, device = _child_step(args)
    print(cuda_peak_mb(step, device) if device.type == "cuda" else rss_probe(step))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--official-repo", default=None,
                        help="checkout of Lynne-Zheng-Linfang/HS-Pose at 8bfc2ff (the real baseline); without "
                             "it the baseline is the re-implementation benchmarks/official_style.py")
    parser.add_argument("--presets", nargs="+", default=["D0"])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--clouds", default="recorded", choices=CLOUDS)
    parser.add_argument("--data", default=None, help="prepared synthetic root, for --clouds depth")
    parser.add_argument("--rounds", type=int, default=3, help="timed rounds per implementation (median)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"],
                        help="bfloat16: hspose's forward under torch.autocast, the losses in float32")
    parser.add_argument("--allocators", nargs="+", default=list(ALLOCATORS), choices=list(ALLOCATORS))
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory measurements")
    parser.add_argument("--loader-data", default=None, help="prepared synthetic root: also time the DataLoader")
    parser.add_argument("--json", help="also write the results here")
    parser.add_argument("--op-count", action="store_true",
                        help="only print top-level operator counts (benchmarks/op_count.py) and exit")
    parser.add_argument("--probe-memory", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--impl", default="hspose", choices=IMPLEMENTATIONS, help=argparse.SUPPRESS)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--allocator", default="default", choices=list(ALLOCATORS), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.official_repo is not None and not (args.probe_memory or args.worker):
        from official_code import check_checkout

        try:
            check_checkout(args.official_repo)
        except (FileNotFoundError, ValueError) as error:
            parser.error(str(error))
    if args.op_count:
        from op_count import print_op_counts

        return print_op_counts(args.presets, train_batch=args.batch, infer_batches=(),
                               official_repo=args.official_repo)
    if args.probe_memory:
        return probe_memory(args)
    if args.worker:
        return serve(*_child_step(args))
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    impls = IMPLEMENTATIONS if args.official_repo else ("official", "hspose")
    print(machine_line(args.threads, device))
    print(f"torch {torch.__version__}, device {device}, {args.dtype}, batch {args.batch}, clouds {args.clouds}, "
          f"median of {args.rounds} interleaved rounds, each implementation and allocator in its own process")
    columns = print_baseline_header(args.official_repo, "forward(do_loss=True) + backward", "", args.allocators)
    print(f"{'preset':6} {'baseline':34}{columns} | {'GEMM':>5} | {'GFLOP/s base/hspose':>19} "
          f"| {'Δloss own/shared':>17} | {'Δgrad own/shared':>17}")
    sub = "".join(f" | {'base s':>8} {'hspose s':>8} {'ratio':>7} {'base MB':>7} {'ours MB':>7}"
                  for _ in args.allocators)
    print(f"{'':6} {'':34}{sub} |")
    rows = []
    for preset in args.presets:
        pair = Pair(preset, args.batch, args.clouds, args.data, device, dtype, args.official_repo, need=impls)
        diff = pair.differences()
        if "shared_loss" in diff and (diff["shared_loss"] > SHARED_SEARCH_LIMITS["loss"]
                                      or diff["shared_grad"] > SHARED_SEARCH_LIMITS["grad"]):
            raise SystemExit(f"{preset}: with the same neighbour sets the steps disagree (Δloss "
                             f"{diff['shared_loss']:.2e}, Δgrad {diff['shared_grad']:.2e})")
        flops = {impl: count_flops(pair.step(impl)) for impl in impls if impl != "official_anomaly"}
        flops.setdefault("official_anomaly", flops["official"])
        common = ["--presets", preset, "--batch", str(args.batch), "--threads", str(args.threads),
                  "--device", args.device, "--dtype", args.dtype, "--clouds", args.clouds]
        if args.data:
            common += ["--data", args.data]
        if args.official_repo:
            common += ["--official-repo", args.official_repo]
        variants = {f"{impl}/{a}": [*common, "--impl", impl, "--allocator", a]
                    for a in args.allocators for impl in impls}
        del pair  # the parent's copies of both models are not needed while the workers run
        # One allocator setting at a time: an official worker holds several GB at batch 16, and
        # every live worker keeps its heap, so all of them at once can exhaust the machine's memory.
        times, peaks = {}, []
        for a in args.allocators:
            group = {name: Worker(__file__, v) for name, v in variants.items() if name.endswith(f"/{a}")}
            times.update(interleaved_worker_medians(group, args.rounds,
                                                    between_rounds=lambda: gemm_peak_gflops(device)))
            peaks.append(times.pop("between_rounds"))
        peak = min(peaks)
        mem = {}
        if not args.no_memory:
            mem = {name: probe_peak_mb(__file__, v) for name, v in variants.items()
                   if not name.startswith("official_anomaly")}
        for baseline in [impl for impl in impls if impl != "hspose"]:
            label = pair_label(args.official_repo, baseline)
            a0 = args.allocators[0]
            row = dict(preset=preset, batch=args.batch, clouds=args.clouds, device=str(device), dtype=args.dtype,
                       threads=args.threads, baseline=label, gemm_peak_gflops=peak, load_average=load_average(),
                       baseline_gflops=flops[baseline] / times[f"{baseline}/{a0}"] / 1e9,
                       hspose_gflops=flops["hspose"] / times[f"hspose/{a0}"] / 1e9, **diff)
            cells = ""
            for a in args.allocators:
                t_base, t_ours = times[f"{baseline}/{a}"], times[f"hspose/{a}"]
                row[f"{a}_baseline_s"], row[f"{a}_hspose_s"], row[f"{a}_ratio"] = t_base, t_ours, t_base / t_ours
                base_mb = mem.get(f"{baseline}/{a}", mem.get(f"official/{a}"))
                row[f"{a}_baseline_peak_mb"], row[f"{a}_hspose_peak_mb"] = base_mb, mem.get(f"hspose/{a}")
                cells += (f" | {t_base:8.2f} {t_ours:8.2f} {t_base / t_ours:6.2f}x "
                          f"{base_mb if base_mb is not None else float('nan'):7.0f} "
                          f"{mem.get(f'hspose/{a}', float('nan')):7.0f}")
            rows.append(row)
            own = f"{diff['own_loss']:.1e}/{diff.get('shared_loss', float('nan')):.1e}"
            grad = f"{diff['own_grad']:.1e}/{diff.get('shared_grad', float('nan')):.1e}"
            print(f"{preset:6} {label:34}{cells} | {peak:5.0f} | {row['baseline_gflops']:9.1f}/"
                  f"{row['hspose_gflops']:<9.1f} | {own:>17} | {grad:>17}", flush=True)
    if not args.no_memory and args.official_repo:
        print("peak MB of the official step are measured without anomaly detection (both rows show them)")
    print(f"load average at the end: {load_average()}")
    if args.loader_data:
        time_loader(args)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return rows


def pair_label(official_repo, baseline: str) -> str:
    if official_repo is None:
        return "re-implementation"
    return "official code, anomaly detection" if baseline == "official_anomaly" else "official code, no anomaly det."


def time_loader(args) -> None:
    from torch.utils.data import DataLoader

    from hspose.data.datasets import PoseDataset
    from hspose.engine.train import _collate

    dataset = PoseDataset(args.loader_data, "Real", "train")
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
