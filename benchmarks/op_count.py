"""Top-level ATen operators of one training step and one inference forward: what a GPU launches.

    python benchmarks/op_count.py [--presets D0] [--train-batch 16] [--infer-batches 1 32] [--points 1028]
                                  [--path accelerator|native|torch] [--official-repo PATH] [--top 0]

Each count is ``hspose.ops.audit.count_operators`` (``torch.profiler``; an operator counts when no
other ATen operator encloses it, the backward's included) of one call after a warm-up call, on CPU:

- ``accelerator`` (default): the code a GPU runs, native kernels off and the accelerator rules on
  (``hspose.ops.accelerator.emulated``: device-side checks, float32 ranking, chunks from the
  device budget, which on CPU is ``CPU_TEMPORARY_BYTES``);
- ``torch``: ``HSPOSE_NATIVE=0`` on CPU (the CPU rules, cache-sized chunks);
- ``native``: CPU with the fused C kernels (their calls are not ATen operators).

The training step is the train-mode forward with the training heads, every ``HSPoseCriterion``
term summed, and the backward; inference is the eval forward under ``inference_mode``. With
``--official-repo`` the official code's ``forward(do_loss=True)`` + backward and its eval forward
are counted on the same batch (``benchmarks/official_code.py``). The other benchmarks print these
counts through :func:`count_rows`.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads libgomp

import argparse  # noqa: E402
import contextlib  # noqa: E402
import sys  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))

from hspose import HSPose, HSPoseConfig  # noqa: E402
from hspose.losses.criterion import HSPoseCriterion  # noqa: E402
from hspose.ops import accelerator, native  # noqa: E402
from hspose.ops.audit import count_operators  # noqa: E402

PATHS = ("accelerator", "torch", "native")


@contextlib.contextmanager
def on_path(path: str):
    """Run hspose on one of :data:`PATHS` (see the module docstring)."""
    if path not in PATHS:
        raise ValueError(f"path must be one of {PATHS}, got {path!r}")
    with contextlib.ExitStack() as stack:
        if path != "native":
            stack.enter_context(native.disabled())
        if path == "accelerator":
            stack.enter_context(accelerator.emulated())
        yield


def _counted(call: Callable[[], object], path: str, top: int = 0) -> tuple[int, list[tuple[str, int]]]:
    with on_path(path):
        call()  # warm-up: first-call set-up stays out of the count
        count, names = count_operators(call)
    return count, names.most_common(top)


def training_call(model: HSPose, batch) -> Callable[[], object]:
    criterion = HSPoseCriterion()

    def step():
        model.train()
        model.zero_grad(set_to_none=True)
        torch.manual_seed(0)
        output = model(batch.points, batch.category, generator=torch.Generator().manual_seed(0))
        torch.stack(list(criterion(output, batch).values())).sum().backward()

    return step


def inference_call(model: HSPose, points: torch.Tensor, category: torch.Tensor) -> Callable[[], object]:
    def forward():
        model.eval()
        with torch.inference_mode():
            model(points, category, generator=torch.Generator().manual_seed(0))

    return forward


def official_calls(official_repo: str, preset: str, model: HSPose):
    """(training step maker, inference maker) of the official code from a checkout, on the parity
    recipe's weights: ``forward(do_loss=True)`` + backward of the summed terms, and the evaluation
    forward with ``generate_RT`` under ``no_grad`` (``benchmarks/official_code.py``)."""
    import official_code

    weights = official_code.synthetic_official_weights(preset)
    networks = {}
    for training in (True, False):
        networks[training] = official_code.load_official(official_repo, preset, training=training)
        networks[training].load_weights(weights)

    def training(batch):
        def step():
            torch.manual_seed(0)  # its in-forward augmentation draws the same branches in every call
            official = networks[True]
            official.network.train()
            official.network.zero_grad(set_to_none=True)
            inputs = official_code.official_training_batch(batch, torch.Generator().manual_seed(0))
            official.training_loss(inputs)[0].backward()
        return step

    def inference(batch):
        category = batch.category
        mean_shape, sym = model.mean_size[category], official_code.symmetry_flags(model.symmetric[category])

        def forward():
            torch.manual_seed(0)
            networks[False].network.eval()
            with torch.no_grad():
                networks[False].infer(batch.points, category, mean_shape, sym)
        return forward

    return training, inference


def _official_count(call: Callable[[], object]) -> int:
    call()
    return count_operators(call)[0]


def count_rows(preset: str = "D0", train_batch: int | None = 16, infer_batches=(1, 32), num_points: int = 1028,
               path: str = "accelerator", official_repo: str | None = None, top: int = 0) -> list[dict]:
    """One row per measurement: {what, preset, batch, path, hspose, official (or None), top}."""
    from bench_train import synthetic_batch

    torch.manual_seed(0)
    model = HSPose(HSPoseConfig.preset(preset))
    official = None if official_repo is None else official_calls(official_repo, preset, model)
    rows = []
    if train_batch:
        batch = synthetic_batch(train_batch, num_points)
        count, names = _counted(training_call(model, batch), path, top)
        rows.append(dict(what="training step", preset=preset, batch=train_batch, path=path, hspose=count,
                         official=None if official is None else _official_count(official[0](batch)), top=names))
    for b in infer_batches:
        batch = synthetic_batch(b, num_points, seed=1)
        count, names = _counted(inference_call(model, batch.points, batch.category), path, top)
        rows.append(dict(what="inference forward", preset=preset, batch=b, path=path, hspose=count,
                         official=None if official is None else _official_count(official[1](batch)), top=names))
    return rows


def format_rows(rows: list[dict]) -> str:
    lines = [f"{'measurement':18} {'preset':6} {'batch':>5} {'path':11} {'hspose ops':>10} {'official ops':>12}"]
    for r in rows:
        official = "" if r["official"] is None else f"{r['official']:>12,}"
        lines.append(f"{r['what']:18} {r['preset']:6} {r['batch']:>5} {r['path']:11} {r['hspose']:>10,} {official}")
        for name, n in r["top"]:
            lines.append(f"    {name:40} {n:>7,}")
    return "\n".join(lines)


def print_op_counts(presets, train_batch: int = 16, infer_batches=(1, 32), num_points: int = 1028,
                    path: str = "accelerator", official_repo: str | None = None, top: int = 0) -> int:
    """Print the count table (for bench_train.py / bench_inference.py ``--op-count``); returns 0."""
    print(f"torch {torch.__version__}, CPU, top-level ATen operators (torch.profiler), one call after a warm-up")
    for preset in presets:
        print(format_rows(count_rows(preset, train_batch, infer_batches, num_points, path, official_repo, top)))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["D0"])
    parser.add_argument("--train-batch", type=int, default=16, help="0: no training step")
    parser.add_argument("--infer-batches", type=int, nargs="*", default=[1, 32])
    parser.add_argument("--points", type=int, default=1028)
    parser.add_argument("--path", default="accelerator", choices=PATHS)
    parser.add_argument("--official-repo", help="a checkout of the official HS-Pose code: count it too")
    parser.add_argument("--top", type=int, default=0, help="also list the N most frequent operators")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    return print_op_counts(args.presets, args.train_batch, args.infer_batches, args.points, args.path,
                           args.official_repo, args.top)


if __name__ == "__main__":
    sys.exit(main())
