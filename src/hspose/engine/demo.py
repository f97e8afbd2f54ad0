"""The main job, end to end on synthetic data: synth → prepare → train → evaluate → report.

Every stage is resumable, so re-running the demo reuses what is already done: the generator
skips finished frames, ``prepare`` skips labelled frames, training resumes from its last
checkpoint (and does nothing once finished), evaluation is re-run (it takes seconds).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from hspose.config import load_config
from hspose.nocs_layout import SEGMENTATION_RESULTS, list_path

__all__ = ["run_demo", "DEMO_CONFIG", "hold_out_scenes", "plot_learning_curve", "learning_curve_table", "TimedHook",
           "training_time_parts"]

log = logging.getLogger("hspose.demo")
DEMO_CONFIG = Path(__file__).resolve().parents[3] / "configs" / "synthetic_demo.yaml"


def _stage(name: str):
    log.info("=== %s ===", name)
    return time.perf_counter()


class TimedHook:
    """A trainer hook that runs ``hook`` and adds the seconds each of its moments took to ``seconds``
    (under the hook's class name): where the demo's training time goes besides the step itself."""

    def __init__(self, hook, seconds: dict[str, float]):
        self.hook, self.seconds, self.name = hook, seconds, type(hook).__name__
        seconds.setdefault(self.name, 0.0)

    @property
    def trainer(self):
        return self.hook.trainer

    @trainer.setter
    def trainer(self, trainer) -> None:  # register_hooks sets it: the wrapped hook needs it
        self.hook.trainer = trainer

    def _timed(self, moment: str) -> None:
        start = time.perf_counter()
        try:
            getattr(self.hook, moment)()
        finally:
            self.seconds[self.name] += time.perf_counter() - start

    def before_train(self) -> None:
        self._timed("before_train")

    def before_step(self) -> None:
        self._timed("before_step")

    def after_step(self) -> None:
        self._timed("after_step")

    def after_train(self) -> None:
        self._timed("after_train")


# the hooks whose time the report names; the others (progress bar, logs) are summed as "logging"
_NAMED_HOOKS = {"LearningCurve": "curve validation", "PreciseBatchNorm": "precise BN",
                "PeriodicCheckpointer": "checkpoints"}


def training_time_parts(total_s: float, data_s: float, hook_s: dict[str, float]) -> dict[str, float]:
    """Split the training stage's ``total_s``: data waiting (``data_s``), the named hooks, the other
    hooks as "logging", and the rest (set-up, augment, forward, backward, optimiser) as "steps"."""
    parts = {"data loading (waiting for the worker)": data_s}
    for name, seconds in hook_s.items():
        label = _NAMED_HOOKS.get(name, "logging (progress, metrics, TensorBoard)")
        parts[label] = parts.get(label, 0.0) + seconds
    parts = {"steps (augment, forward, backward, optimiser; with set-up)": total_s - sum(parts.values()), **parts}
    return parts


def plot_training_curve(metrics_path: Path, out_path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    if not records:
        return None
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot([r["step"] for r in records], [r["total"] for r in records], label="total loss")
    for key in ("translation", "axis_y_l1", "size_residual"):
        if key in records[0]:
            ax.plot([r["step"] for r in records], [r[key] for r in records], label=key, alpha=0.7)
    ax.set_xlabel("step")
    ax.set_ylabel("weighted loss")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
    return out_path


FIT_LIST, VALIDATION_LIST = "Real/train_fit_list.txt", "Real/validation_list.txt"


def hold_out_scenes(root: str | Path, every: int = 5) -> tuple[str, str]:
    """Split the synthetic training list by scene: every ``every``-th scene is the validation split.

    Writes ``FIT_LIST`` and ``VALIDATION_LIST`` (relative to ``root``) and returns them. Recipes are
    chosen on this split, drawn from the training instances, never on the test frames.
    """
    root = Path(root)
    frames = [line.strip() for line in list_path(root, "Real", "train").read_text().splitlines() if line.strip()]
    scenes = sorted({f.rsplit("/", 1)[0] for f in frames})
    held = set(scenes[::every])
    if not held or len(held) == len(scenes):
        raise ValueError(f"{root}: {len(scenes)} training scenes cannot be split every {every}")
    from hspose.fileio import atomic_write_text

    for name, keep in ((FIT_LIST, False), (VALIDATION_LIST, True)):
        chosen = [f for f in frames if (f.rsplit("/", 1)[0] in held) == keep]
        atomic_write_text(root / name, "\n".join(chosen) + "\n")
    return FIT_LIST, VALIDATION_LIST


def _curve_records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def plot_learning_curve(curve_path: Path, out_path: Path) -> Path | None:
    """Held-out median y/x-axis errors (°) and translation error (cm) against the step, with the
    constant predictor's axis errors as dashed lines."""
    return _plot_curve(_curve_records(curve_path), out_path)


def _plot_curve(records: list[dict], out_path: Path) -> Path | None:
    if not records:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in records]
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for key, label, color in (("y_deg", "y axis", "tab:green"), ("x_deg", "x axis", "tab:red")):
        ax.plot(steps, [r[key] for r in records], marker="o", ms=3, color=color, label=f"{label} (°)")
        ax.axhline(records[-1][f"constant_{key}"], color=color, ls="--", lw=1,
                   label=f"{label}, constant predictor")
    ax.set_xlabel("training step")
    ax.set_ylabel("median angle error (°)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    right = ax.twinx()
    right.plot(steps, [r["t_cm"] for r in records], marker="s", ms=3, color="tab:blue", label="translation (cm)")
    right.set_ylabel("median translation error (cm)")
    right.set_ylim(bottom=0)
    lines = ax.get_legend_handles_labels()
    more = right.get_legend_handles_labels()
    ax.legend(lines[0] + more[0], lines[1] + more[1], fontsize=7, loc="upper right")
    ax.set_title("held-out error during training", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
    return out_path


def learning_curve_table(curve_path: Path) -> str | None:
    """Markdown: the first and last learning-curve records next to the constant predictor."""
    return _curve_table(_curve_records(curve_path))


def _curve_table(records: list[dict]) -> str | None:
    if not records:
        return None
    rows = ["| | median y axis (°) | median x axis (°) | median translation (cm) |", "|---|---:|---:|---:|"]
    for r in ([records[0], records[-1]] if len(records) > 1 else records):
        rows.append(f"| network, step {r['step']} | {r['y_deg']:.1f} | {r['x_deg']:.1f} | {r['t_cm']:.2f} |")
    last = records[-1]
    rows.append(f"| constant predictor (training mean axes) | {last['constant_y_deg']:.1f} | "
                f"{last['constant_x_deg']:.1f} | — |")
    return "\n".join(rows)


def _validation_report(trainer, eval_dir: Path, timings: dict, training_parts: dict) -> Path:
    """``--validate``'s report: the learning curve and the trained network's median axis and
    translation errors on every object of the held-out training scenes (ground-truth masks), next to
    the constant predictor's. No test frame is read."""
    from hspose.engine.hooks import LearningCurve
    from hspose.fileio import atomic_write_text

    start = time.perf_counter()
    sampled = trainer.build_learning_curve()
    every_object = LearningCurve(0, sampled.dataset, len(sampled.dataset), sampled.constant, seed=sampled.seed,
                                 batch_size=sampled.batch_size)
    every_object.trainer = trainer
    errors = every_object.evaluate()
    timings["validate_s"] = time.perf_counter() - start
    records = _curve_records(trainer.out_dir / "learning_curve.jsonl")
    eval_dir.mkdir(parents=True, exist_ok=True)
    plot = _plot_curve(records, eval_dir / "learning_curve.png")
    final = (f"| | median y axis (°) | median x axis (°) | median translation (cm) |\n|---|---:|---:|---:|\n"
             f"| network, step {trainer.step} | {errors['y_deg']:.1f} | {errors['x_deg']:.1f} | "
             f"{errors['t_cm']:.2f} |\n"
             f"| constant predictor (training mean axes) | {errors['constant_y_deg']:.1f} | "
             f"{errors['constant_x_deg']:.1f} | — |")
    wall = _wall_time(timings, training_parts)
    text = (f"# hspose demo --validate\n\nTrained without every 5th training scene; scored on the "
            f"{len(sampled.dataset)} objects of those held-out scenes (ground-truth masks). The test frames are "
            f"not scored.\n\n## Every held-out object\n\n{final}\n\n")
    if plot:
        text += (f"## Learning curve ({len(sampled.items)} fixed held-out objects)\n\n![learning curve]({plot.name})"
                 f"\n\n{_curve_table(records)}\n\n")
    text += f"## Wall time\n\n{wall}\n"
    report = atomic_write_text(eval_dir / "validation.md", text)
    log.info("held-out training scenes, all %d objects:\n%s", len(sampled.dataset), final)
    log.info("report: %s", report)
    return report


def _demo_config(config_path, data_dir: Path, train_dir: Path, overrides, validate: bool):
    """The demo's config: its folders, the generator's detections, and (``validate``) the held-out lists."""
    held_out = [f"data.train_list={FIT_LIST}", f"eval.curve_list={VALIDATION_LIST}"] if validate else []
    return load_config(config_path or DEMO_CONFIG, [f"data.root={data_dir}", f"train.out_dir={train_dir}",
                                                    f"eval.detections={data_dir / SEGMENTATION_RESULTS}",
                                                    *held_out, *(overrides or [])])


def _train(config, train_dir: Path, start: float):
    """Train (or resume) to ``train.steps``. Returns (trainer or None when already trained, the time
    by part), or None when training was interrupted."""
    import torch

    from hspose.engine.train import Trainer, latest_checkpoint, training_threads

    last = latest_checkpoint(train_dir)
    if last is not None and last.name == f"step_{config.train.steps:07d}.pt":
        log.info("already trained: %s", last)
        return None, {}
    torch.set_num_threads(training_threads(config))  # the demo is an entry point: as `hspose train` sets it
    trainer = Trainer(config, resume=True)
    hook_seconds: dict[str, float] = {}
    trainer.register_hooks([TimedHook(hook, hook_seconds) for hook in trainer.build_hooks()])
    result = trainer.run()
    if result["interrupted"]:
        log.warning("training interrupted at step %d; re-run the demo to continue it", result["step"])
        return None
    return trainer, training_time_parts(time.perf_counter() - start, trainer.data_time, hook_seconds)


def _evaluate(config, train_dir: Path, eval_dir: Path, checkpoint: Path, timings: dict):
    """The trained network on the test split (results, overlays) and, when its step-0 checkpoint is
    there, the untrained one on the same frames. Returns (result, untrained result or None, overlays)."""
    from hspose.checkpoint import load_model
    from hspose.engine.evaluate import evaluate_model, render_overlays

    start = _stage("4/4 evaluate on the synthetic test split with its detections")
    step0 = train_dir / "checkpoints" / "step_0000000.pt"
    model = load_model(checkpoint)
    untrained = load_model(step0) if step0.is_file() else None
    result = evaluate_model(model, config, split="real_test", detections=config.eval.detections,
                            results_dir=eval_dir / "results", progress=True)
    overlays = render_overlays(config, result["frames"], eval_dir / "overlays", 4, "real_test")
    timings["evaluate_s"] = time.perf_counter() - start
    before = None
    if untrained is not None:
        start = time.perf_counter()
        before = evaluate_model(untrained, config, split="real_test", detections=config.eval.detections)
        timings["evaluate untrained_s"] = time.perf_counter() - start
    return result, before, overlays


_WHERE = "held-out test frames, ground-truth masks"


def _wall_time(timings: dict, training_parts: dict) -> str:
    wall = "\n".join(f"- {k[:-2]}: {v:.0f} s" for k, v in timings.items())
    if training_parts:
        wall += "\n\nTraining, by part:\n" + "\n".join(f"- {k}: {v:.0f} s" for k, v in training_parts.items())
    return wall


def _report_sections(config, train_dir: Path, eval_dir: Path, before, overlays, wall: str, train_frames: int,
                     test_frames: int) -> dict[str, str]:
    """The demo report's sections besides the metrics: curves, the untrained baseline, overlays, time."""
    from hspose.evaluation.report import format_table

    sections = {}
    curve_records = _curve_records(train_dir / "learning_curve.jsonl")
    learning = _plot_curve(curve_records, eval_dir / "learning_curve.png")
    if learning:
        sections[f"Learning curve ({config.eval.curve_samples} fixed objects of the {_WHERE})"] = (
            f"![learning curve]({learning.name})\n\n{_curve_table(curve_records)}")
    curve = plot_training_curve(train_dir / "metrics.jsonl", eval_dir / "training_loss.png")
    if curve:
        sections["Training loss"] = f"![training loss]({curve.name})"
    if before is not None:
        sections["Before training (step 0), same frames and seed"] = format_table(
            before["metrics"], before["box_metrics"], per_category=False)
    if overlays:
        sections["Qualitative results (ground truth white, prediction green)"] = "\n".join(
            f"![{p.stem}](overlays/{p.name})" for p in overlays)
    sections["Wall time of this run (stages already done are reused)"] = wall
    sections["What this is"] = (
        f"A narrow HS-Pose ({config.model}) trained for {config.train.steps} steps of batch "
        f"{config.train.batch_size} on {train_frames} synthetic frames, evaluated on {test_frames} held-out frames "
        "with the generator's imperfect detections. It demonstrates the pipeline; paper-level accuracy needs the "
        "real data and the full schedule (README: 'Reproduce the paper').")
    return sections


def _log_summary(result, timings: dict, training_parts: dict, train_dir: Path, eval_dir: Path, report: Path,
                 checkpoint: Path) -> None:
    from hspose.evaluation.report import format_table

    log.info("\n%s", format_table(result["metrics"], result["box_metrics"], per_category=False))
    log.info("wall time: %s", ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in timings.items()))
    if training_parts:
        log.info("training:  %s", ", ".join(f"{k.split(' (')[0]} {v:.0f} s" for k, v in training_parts.items()))
    table = _curve_table(_curve_records(train_dir / "learning_curve.jsonl"))
    if table:
        log.info("held-out median errors (%s):\n%s", _WHERE, table)
    log.info("report:      %s", report)
    log.info("checkpoint:  %s", checkpoint)
    log.info("results:     %s", eval_dir / "results")
    log.info("tensorboard: tensorboard --logdir %s", train_dir / "tensorboard")


def run_demo(out_dir: str | Path = "runs/demo", config_path: str | Path | None = None, *, train_frames: int = 400,
             test_frames: int = 60, seed: int = 0, workers: int = 2, overrides: list[str] | None = None,
             frames_per_scene: int = 5, validate: bool = False) -> Path | None:
    """Run the demo into ``out_dir``; ``validate`` trains without the held-out training scenes
    (:func:`hold_out_scenes`), draws the learning curve on them and scores every held-out object
    instead of the test frames (``eval/validation.md``): the mode recipes are chosen in.
    Returns the report's path, or None when training was interrupted (SIGINT/SIGTERM)."""
    import torch

    from hspose.engine.train import Trainer, _stop_log_file, latest_checkpoint, training_threads
    from hspose.evaluation.report import write_report
    from hspose.prepare import prepare
    from hspose.synth import generate_dataset

    out_dir = Path(out_dir)
    data_dir, train_dir, eval_dir = out_dir / "data", out_dir / "train", out_dir / "eval"
    config = _demo_config(config_path, data_dir, train_dir, overrides, validate)
    timings = {}
    start = _stage(f"1/4 synthetic data: {train_frames} train + {test_frames} test frames → {data_dir}")
    # few views per layout, so that even a small test split covers every category
    generate_dataset(data_dir, train_frames, test_frames, seed, workers=workers, progress=True,
                     frames_per_scene=frames_per_scene)
    timings["synth_s"] = time.perf_counter() - start
    start = _stage("2/4 prepare (labels, model points, lists)")
    prepare(data_dir, workers=workers)
    timings["prepare_s"] = time.perf_counter() - start
    if validate:
        hold_out_scenes(data_dir)
    start = _stage(f"3/4 train {config.train.steps} steps ({config.model})")
    trained = _train(config, train_dir, start)
    if trained is None:
        return None
    trainer, training_parts = trained
    timings["train_s"] = time.perf_counter() - start
    checkpoint = latest_checkpoint(train_dir)
    if validate:  # the test frames are not scored: the recipe is judged on the held-out training scenes only
        if trainer is None:  # trained by an earlier run: the newest checkpoint, as the trainer resumes it
            torch.set_num_threads(training_threads(config))
            trainer = Trainer(config, resume=True)
            _stop_log_file(trainer)
        return _validation_report(trainer, eval_dir, timings, training_parts)
    result, before, overlays = _evaluate(config, train_dir, eval_dir, checkpoint, timings)
    sections = _report_sections(config, train_dir, eval_dir, before, overlays, _wall_time(timings, training_parts),
                                train_frames, test_frames)
    report = write_report(eval_dir, result["metrics"], result["box_metrics"], title="hspose demo (synthetic data)",
                          extra_sections=sections, speed=result["speed"])
    _log_summary(result, timings, training_parts, train_dir, eval_dir, report, checkpoint)
    return report
