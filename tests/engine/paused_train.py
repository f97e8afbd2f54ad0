"""``python paused_train.py STEP MARKER <hspose arguments>``: the ``hspose`` CLI, with training held
for good right after the checkpoint of step STEP is written, MARKER written to say so.

A test that kills a run waits for MARKER and then kills it: the run can neither finish before the
kill nor be killed before its checkpoint, whatever the machine's speed. The held process leaves
when its parent does, so a failed test leaves no process behind.
"""

import os
import sys
import time
from pathlib import Path

from hspose.cli import main
from hspose.engine import hooks


def hold_after(step: int, marker: Path):
    checkpoint_after_step = hooks.PeriodicCheckpointer.after_step

    def after_step(self):
        checkpoint_after_step(self)
        if self.trainer.step == step:
            marker.write_text(f"{step}\n")
            parent = os.getppid()
            while os.getppid() == parent:
                time.sleep(0.05)
            os._exit(3)

    hooks.PeriodicCheckpointer.after_step = after_step


if __name__ == "__main__":
    hold_after(int(sys.argv[1]), Path(sys.argv[2]))
    sys.exit(main(sys.argv[3:]))
