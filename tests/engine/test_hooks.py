"""Trainer hooks: the moments they see, extension by subclassing, stopping from a hook."""

from engine_helpers import tiny_overrides

from hspose.checkpoint import load_checkpoint
from hspose.config import load_config
from hspose.engine.hooks import HookBase, PeriodicCheckpointer
from hspose.engine.train import Trainer, latest_checkpoint


class Recorder(HookBase):
    def __init__(self):
        self.calls = []

    def before_train(self):
        self.calls.append(("before_train", self.trainer.step))

    def before_step(self):
        self.calls.append(("before_step", self.trainer.step))

    def after_step(self):
        self.calls.append(("after_step", self.trainer.step, round(self.trainer.last_values["total"], 6)))

    def after_train(self):
        self.calls.append(("after_train", self.trainer.step))


class RecordingTrainer(Trainer):
    def build_hooks(self):
        self.recorder = Recorder()
        return [self.recorder, *super().build_hooks()]


def test_hooks_see_every_moment_in_order(synthetic_root, tmp_path):
    trainer = RecordingTrainer(load_config(None, tiny_overrides(synthetic_root, tmp_path, 3)))
    result = trainer.run()
    names = [c[0] for c in trainer.recorder.calls]
    assert names == ["before_train"] + ["before_step", "after_step"] * 3 + ["after_train"]
    assert [c[1] for c in trainer.recorder.calls if c[0] == "after_step"] == [1, 2, 3]
    assert trainer.recorder.calls[-2][2] == round(result["last"]["total"], 6)
    assert any(isinstance(h, PeriodicCheckpointer) for h in trainer.hooks)


class StopAtTwo(HookBase):
    def after_step(self):
        if self.trainer.step == 2:
            self.trainer.request_stop()


def test_a_hook_can_stop_training_with_a_checkpoint(synthetic_root, tmp_path):
    overrides = tiny_overrides(synthetic_root, tmp_path, 10, **{"train.checkpoint_every": 100})
    trainer = Trainer(load_config(None, overrides))
    trainer.register_hooks([StopAtTwo(), *trainer.build_hooks()])
    result = trainer.run()
    assert result["interrupted"] and result["step"] == 2
    assert load_checkpoint(latest_checkpoint(tmp_path))["step"] == 2
