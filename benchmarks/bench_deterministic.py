"""Cost of ``train.deterministic`` (the default): interleaved training steps of the demo model.

    python benchmarks/bench_deterministic.py     # needs the demo's data: make demo (runs/demo/data)

configs/synthetic_demo.yaml (narrow D0, 512 points, batch 8, 2 threads), one fixed batch, 12
rounds alternating deterministic off/on in one process; medians of the last 10 of each.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import statistics  # noqa: E402
import time  # noqa: E402

from hspose.config import load_config  # noqa: E402
from hspose.engine.train import Trainer, collate  # noqa: E402


def main() -> None:
    config = load_config("configs/synthetic_demo.yaml", ["data.root=runs/demo/data", "train.out_dir=runs/bench_det",
                                                          "data.workers=0"])
    trainer = Trainer(config)
    dataset, _ = trainer.datasets()
    batch = collate([dataset[i] for i in range(8)])
    wall: dict[bool, list[float]] = {True: [], False: []}
    cpu: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(12):
        for flag in (False, True):
            trainer.config.train.deterministic = flag
            w, c = time.perf_counter(), time.process_time()
            trainer.train_step(batch)
            wall[flag].append(time.perf_counter() - w)
            cpu[flag].append(time.process_time() - c)
    for flag in (False, True):
        print(f"deterministic={flag}: median wall {statistics.median(wall[flag][2:]):.3f} s, "
              f"median CPU {statistics.median(cpu[flag][2:]):.3f} s")
    print(f"ratio on/off: wall {statistics.median(wall[True][2:]) / statistics.median(wall[False][2:]):.3f}, "
          f"CPU {statistics.median(cpu[True][2:]) / statistics.median(cpu[False][2:]):.3f}")


if __name__ == "__main__":
    main()
