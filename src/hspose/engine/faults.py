"""Faults inside a long training run, turned into one line or a counted skip.

- A sample whose files went bad after the index was built (a truncated PNG, a deleted mask) is
  replaced by the next readable item, deterministically, and reported: :class:`SkipUnreadable`
  wraps the training dataset and returns the names it skipped beside each sample; the trainer
  warns in the main process and counts them in ``metrics.jsonl`` (``skipped_samples``).
- A DataLoader worker killed by a signal (the out-of-memory killer sends SIGKILL) ends the run
  with :class:`TrainingFault`: which worker, the signal, the steps and samples it held, and how
  to resume; the CLI prints it as one line.
"""

from __future__ import annotations

import logging
import re
import signal

from torch.utils.data import Dataset

from hspose.structures import PoseSample, collate

__all__ = ["TrainingFault", "SkipUnreadable", "collate_with_skips", "worker_death"]

log = logging.getLogger("hspose.train")
_WORKER_PIDS = re.compile(r"DataLoader worker \(pid(?:\(s\))? ([\d, ]+)\)")


class TrainingFault(RuntimeError):
    """A run stopped by a fault outside its inputs (a killed worker); the message says how to go on."""


class SkipUnreadable(Dataset):
    """``dataset[index]`` → (sample, names of the items skipped on the way).

    An item that raises ``ValueError`` or ``OSError`` (its depth, mask or label damaged since the
    index was built) is replaced by the following items of the same draw, in order, until one
    reads; every item unreadable is an error. The replacement depends only on the index, so a
    resumed run draws what the uninterrupted one drew.
    """

    def __init__(self, dataset, describe=None):
        self.dataset = dataset
        self.describe = describe or (lambda item: f"item {item}")

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> tuple[PoseSample, tuple[str, ...]]:
        index, size = int(index), len(self.dataset)
        skipped: list[str] = []
        for offset in range(size):
            # the same draw (index // size) of the next item
            candidate = index - index % size + (index % size + offset) % size
            try:
                return self.dataset[candidate], tuple(skipped)
            except (ValueError, OSError) as error:
                skipped.append(f"{self.describe(candidate % size)}: {error}")
        raise ValueError(f"no readable training sample left: all {size} items fail (the first: {skipped[0]})")


def collate_with_skips(items: list[tuple[PoseSample, tuple[str, ...]]]) -> tuple[PoseSample, list[str]]:
    return collate([sample for sample, _ in items]), [name for _, names in items for name in names]


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def worker_death(error: BaseException, iterator, step: int, first_step: int, describe_step,
                 last_checkpoint) -> TrainingFault | None:
    """The :class:`TrainingFault` for a RuntimeError of torch's DataLoader about a dead worker, else None.

    ``iterator``: the DataLoader iterator (its workers and outstanding batches are read, if it has
    them), started at step ``first_step``; ``describe_step(step)``: the names of a step's samples;
    ``last_checkpoint``: the path a resume starts from, or None.
    """
    match = _WORKER_PIDS.search(str(error))
    if not isinstance(error, RuntimeError) or match is None:
        return None
    pids = {int(p) for p in match.group(1).replace(" ", "").split(",") if p}
    workers = list(getattr(iterator, "_workers", []) or [])
    parts = []
    for worker_id, process in enumerate(workers):
        if process.pid not in pids and process.exitcode in (None, 0):
            continue
        code = process.exitcode
        how = (f"killed by {_signal_name(-code)}" + (" (the out-of-memory killer sends this)"
                                                      if -code == signal.SIGKILL else "")
               if code is not None and code < 0 else f"exited with code {code}")
        # batches handed to this worker and not yet received: (batch number since the loader started,)
        held = sorted(idx for idx, info in dict(getattr(iterator, "_task_info", {})).items()
                      if len(info) == 1 and info[0] == worker_id)
        steps = [first_step + idx for idx in held]
        samples = [name for s in steps[:2] for name in describe_step(s)]
        what = (f"; it held steps {', '.join(map(str, steps))} (samples {', '.join(samples[:6])}"
                f"{', …' if len(samples) > 6 else ''})" if steps else "")
        parts.append(f"DataLoader worker {worker_id} (pid {process.pid}) {how}{what}")
    if not parts:
        parts.append(f"a DataLoader worker (pid {', '.join(map(str, sorted(pids)))}) died")
    resume = (f"resume from {last_checkpoint} with the same command and --resume" if last_checkpoint
              else "no checkpoint was written yet: start the run again")
    return TrainingFault(f"training stopped at step {step}: {'; '.join(parts)}; {resume} "
                         "(fewer data.workers or a smaller train.batch_size needs less memory)")
