"""What a training run reads: its sources, the loaders of each rank's batches, the held-out sets.

The sources are built once per run (building the index reads every label file). Every loader
has its own generator, so creating an iterator never draws from the global RNG that dropout
uses (a resumed run creates its iterator at another point). The training loader draws this
rank's share of the sample positions from the current step on (:mod:`hspose.engine.sampling`);
precise BN reads the positions past the end of training, which no step draws.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from hspose.categories import symmetry_flags
from hspose.config import ExperimentConfig
from hspose.data.datasets import MixedDataset, MixedSourceSampler, PoseDataset
from hspose.engine.faults import SkipUnreadable, collate_with_skips
from hspose.engine.sampling import RankSampler
from hspose.structures import collate

__all__ = ["TrainingData", "build_datasets", "training_axes", "held_out_dataset"]


def build_datasets(config: ExperimentConfig) -> tuple[MixedDataset, list[float]]:
    """The training sources of ``data.sources`` and their sampling probabilities."""
    d = config.data
    sources = list(d.sources)
    if not sources or any(s not in ("Real", "CAMERA") for s in sources):
        raise ValueError(f"data.sources must be a non-empty list of 'Real' / 'CAMERA', got {sources}")
    datasets = [PoseDataset(d.root, source, "train", num_points=d.num_points, seed=config.seed + i,
                            min_points=d.min_points, mean_size_source=d.mean_size_source,
                            handle_visibility=d.handle_visibility, mask_noise_p=d.mask_noise_p,
                            camera_depth=d.camera_depth,
                            list_file=Path(d.root) / d.train_list if d.train_list and source == "Real" else None)
                for i, source in enumerate(sources)]
    if len(sources) == 1:
        probabilities = [1.0]
    else:
        probabilities = [d.camera_fraction if s == "CAMERA" else 1.0 - d.camera_fraction for s in sources]
    return MixedDataset(datasets), probabilities


def training_axes(dataset: MixedDataset) -> tuple[np.ndarray, np.ndarray]:
    """(rotations (n, 3, 3), x-axis defined (n,)) of every training item, read from the index."""
    rotations, valid = [], []
    for part in dataset.datasets:
        rotation, handle = part.index.rotation, part.index.handle
        symmetric = np.array([symmetry_flags(int(c), bool(h))[0] > 0.5 for c, h in zip(part.categories, handle)],
                             dtype=bool)
        rotations.append(np.asarray(rotation, np.float64))
        valid.append(~symmetric)
    return np.concatenate(rotations), np.concatenate(valid)


def held_out_dataset(config: ExperimentConfig) -> PoseDataset:
    """The learning curve's items: ``eval.curve_list`` of the Real training split, else the Real test split."""
    d, e = config.data, config.eval
    split = "train" if e.curve_list else "test"
    list_file = Path(d.root) / e.curve_list if e.curve_list else None
    return PoseDataset(d.root, "Real", split, num_points=d.num_points, seed=e.seed, min_points=d.min_points,
                       mean_size_source=d.mean_size_source, handle_visibility=d.handle_visibility,
                       mask_noise_p=0.0, list_file=list_file)


class TrainingData:
    """The sources of one run and the loaders of one rank (``rank`` of ``world``) on ``device``."""

    def __init__(self, config: ExperimentConfig, rank: int, world: int, device: torch.device):
        self.config, self.rank, self.world, self.device = config, rank, world, device
        self._datasets: tuple[MixedDataset, list[float]] | None = None
        self.sampler: RankSampler | None = None  # the training loader's, once one is made

    def datasets(self) -> tuple[MixedDataset, list[float]]:
        """The training sources, built once (building the index reads every label file)."""
        if self._datasets is None:
            self._datasets = build_datasets(self.config)
        return self._datasets

    def data_loader(self, sampler: Sampler[int], seed_offset: int, skipping: bool = True) -> DataLoader:
        """Batches of ``sampler``'s items; ``skipping``: (samples, names of the unreadable items
        replaced for them) (:mod:`hspose.engine.faults`), else the samples alone."""
        dataset, _ = self.datasets()
        workers = self.config.data.workers
        # Its own generator: creating an iterator draws a base seed, which must not come from the
        # global RNG that dropout uses (a resumed run creates its iterator at another point).
        generator = torch.Generator().manual_seed(self.config.seed + seed_offset)
        source = SkipUnreadable(dataset, dataset.item_name) if skipping else dataset
        return DataLoader(source, batch_size=self.config.train.batch_size, sampler=sampler, num_workers=workers,
                          collate_fn=collate_with_skips if skipping else collate, generator=generator,
                          pin_memory=self.device.type == "cuda", prefetch_factor=4 if workers else None,
                          drop_last=True)

    def loader(self, step: int, skipping: bool = False) -> DataLoader:
        """Training batches from ``step`` on: this rank's share of the sample positions
        (``skipping``: as the loop reads them, with the unreadable items replaced and named)."""
        dataset, probabilities = self.datasets()
        batch = self.config.train.batch_size
        total_positions = self.config.train.steps * self.world * batch
        base = MixedSourceSampler(dataset.sizes, probabilities, num_samples=total_positions, seed=self.config.seed)
        self.sampler = RankSampler(base, batch, self.rank, self.world, step, self.config.train.steps)
        return self.data_loader(self.sampler, seed_offset=3 + self.rank, skipping=skipping)

    def step_samples(self, step: int) -> list[str]:
        """The frames and instances this rank draws at ``step`` (for fault messages)."""
        dataset, _ = self.datasets()
        return [dataset.item_name(self.sampler.base.index_at(p)) for p in self.sampler.positions(step)]

    def past_the_end_loader(self, num_batches: int) -> DataLoader:
        """``num_batches`` batches of the sample positions after the last training step's (precise BN)."""
        dataset, probabilities = self.datasets()
        batch = self.config.train.batch_size
        first = self.config.train.steps * self.world * batch
        sampler = MixedSourceSampler(dataset.sizes, probabilities, num_samples=first + num_batches * batch,
                                     seed=self.config.seed, start=first)
        return self.data_loader(sampler, seed_offset=4)
