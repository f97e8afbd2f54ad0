"""Training throughput: forward + losses + backward + Ranger step at batch 16, side by side with
the official-style inference forward at the same batch, and the data loader's share.

    python benchmarks/bench_train.py [--presets A0 D0] [--batch 16] [--rounds 3] [--data runs/demo/data]

The official code cannot train without CUDA, so the reference is its inference forward
(benchmarks/official_style.py) on the same weights and batch; the target is a training step no
slower than twice that forward. With ``--data`` (a prepared synthetic root) it also times the
DataLoader (2 workers) delivering batches of real samples.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from official_style import official_forward  # noqa: E402

from hspose import HSPose, HSPoseConfig  # noqa: E402
from hspose.data.augment import Augmenter  # noqa: E402
from hspose.engine.optim import build_optimizer  # noqa: E402
from hspose.losses.criterion import HSPoseCriterion  # noqa: E402
from hspose.structures import PoseSample  # noqa: E402


def synthetic_batch(batch: int, seed: int = 0) -> PoseSample:
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(batch, 3, 3, generator=g))
    rotation = q * torch.linalg.det(q).sign().view(-1, 1, 1)
    size = torch.rand(batch, 3, generator=g) * 0.2 + 0.05
    translation = torch.tensor([0.0, 0.0, 0.8]) + 0.1 * torch.randn(batch, 3, generator=g)
    local = (torch.rand(batch, 1028, 3, generator=g) - 0.5) * size.unsqueeze(1)
    points = local @ rotation.transpose(1, 2) + translation.unsqueeze(1)
    category = torch.randint(0, 6, (batch,), generator=g)
    symmetry = torch.zeros(batch, 4)
    return PoseSample(points, category, rotation, translation, size, size.clone(), symmetry, local[:, :1024].clone())


def make_runners(model, criterion, augmenter, optimizer, generator, aug_generator, batch):
    def step():
        model.train()
        sample = augmenter(batch, aug_generator)
        output = model(sample.points, sample.category, generator=generator)
        loss = torch.stack(list(criterion(output, sample).values())).sum()
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        optimizer.step()

    def official():
        model.eval()
        official_forward(model, batch.points, batch.category, torch.Generator().manual_seed(0))

    return step, official


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["A0", "D0"])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--data", default=None, help="prepared synthetic root: also time the DataLoader")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    batch = synthetic_batch(args.batch)
    print(f"batch {args.batch}, {args.threads} threads")
    print(f"{'preset':6} {'train step s':>12} {'samples/s':>9} {'official fwd s':>14} {'step/fwd':>8}")
    step_times = {}
    for preset in args.presets:
        model = HSPose(HSPoseConfig.preset(preset))
        criterion, augmenter = HSPoseCriterion(), Augmenter()
        optimizer = build_optimizer(model.parameters())
        generator, aug_generator = torch.Generator().manual_seed(0), torch.Generator().manual_seed(1)

        step, official = make_runners(model, criterion, augmenter, optimizer, generator, aug_generator, batch)

        step()  # warm-up
        times = {"train": [], "official": []}
        for _ in range(args.rounds):
            for name, fn in (("official", official), ("train", step)):
                start = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - start)
        t_train, t_off = statistics.median(times["train"]), statistics.median(times["official"])
        step_times[preset] = t_train
        print(f"{preset:6} {t_train:12.2f} {args.batch / t_train:9.2f} {t_off:14.2f} {t_train / t_off:8.2f}")
    if args.data:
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
              f"({args.batch / per_batch:.1f} samples/s); share of a step if not overlapped: " +
              ", ".join(f"{p} {per_batch / (per_batch + t):.0%}" for p, t in step_times.items()))


if __name__ == "__main__":
    main()
