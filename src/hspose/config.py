"""Experiment configuration: dataclasses validated from YAML, with ``--set a.b=value`` overrides.

An unknown key is an error that lists the valid keys, and so is a value of the wrong type or out
of its range (each field's bounds or choices sit beside it, in ``_field``); the resolved
configuration is saved with every checkpoint and at the top of the training log.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from hspose.losses.criterion import LossWeights
from hspose.model.hspose import HSPoseConfig

__all__ = ["DataConfig", "AugmentConfig", "LossConfig", "OptimConfig", "TrainConfig", "EvalConfig",
           "ExperimentConfig", "load_config", "apply_overrides", "config_to_dict", "model_config"]


def _field(default: Any = dataclasses.MISSING, *, factory: Any = dataclasses.MISSING, low: float | None = None,
           high: float | None = None, above: float | None = None, choices: tuple | None = None):
    """A config field with its valid range: ``low <= v <= high``, ``v > above``, or ``v in choices``."""
    metadata = {k: v for k, v in (("low", low), ("high", high), ("above", above), ("choices", choices))
                if v is not None}
    if factory is not dataclasses.MISSING:
        return field(default_factory=factory, metadata=metadata)
    return field(default=default, metadata=metadata)


def _check_range(key: str, value: Any, metadata: typing.Mapping) -> None:
    if value is None or not metadata:
        return
    choices = metadata.get("choices")
    items = value if isinstance(value, (list, tuple)) else [value]
    if choices is not None:
        bad = [v for v in items if v not in choices]
        if bad:
            raise ValueError(f"{key}={value!r}: must be {' or '.join(map(repr, choices))}")
        return
    low, high, above = metadata.get("low"), metadata.get("high"), metadata.get("above")
    for v in items:
        if (low is not None and v < low) or (high is not None and v > high) or (above is not None and v <= above):
            bounds = [f">= {low}" if low is not None else None, f"> {above}" if above is not None else None,
                      f"<= {high}" if high is not None else None]
            raise ValueError(f"{key}={value!r}: must be {' and '.join(b for b in bounds if b)}")


@dataclass
class DataConfig:
    root: str = "data/synthetic"
    # "Real" (REAL275 or the synthetic set), "CAMERA", or both for CAMERA+Real mixing.
    sources: list[str] = _field(factory=lambda: ["Real"], choices=("Real", "CAMERA"))
    camera_fraction: float = _field(0.75, low=0.0, high=1.0)  # CAMERA+Real: P(a sample comes from CAMERA)
    num_points: int = _field(1028, low=16)
    workers: int = _field(2, low=0)
    mean_size_source: str = _field("real", choices=("real", "camera"))
    handle_visibility: str = _field("auto", choices=("auto", "file", "visible"))
    mask_noise_p: float = _field(0.5, low=0.0, high=1.0)
    min_points: int = _field(50, low=1)
    # CAMERA depth: "plain" _depth.png (foreground only, what HS-Pose uses) or "composed"
    # (camera_full_depths/<split>/<folder>/<frame>_composed.png, objects over the real background).
    camera_depth: str = _field("plain", choices=("plain", "composed"))
    # A list file (relative to root) replacing Real/train_list.txt, e.g. the training frames
    # without the scenes held out for choosing a recipe (hspose.engine.demo.hold_out_scenes).
    train_list: str | None = None


@dataclass
class AugmentConfig:
    p_box: float = _field(0.3, low=0.0, high=1.0)
    p_pose: float = _field(0.3, low=0.0, high=1.0)
    p_cage: float = _field(0.3, low=0.0, high=1.0)
    p_stretch: float = _field(0.2, low=0.0, high=1.0)


@dataclass
class LossConfig:
    weights: dict[str, float] = field(default_factory=dict)  # overrides of LossWeights fields
    # The official plane fit returns an unsigned plane offset, so the vote t/s terms are not zero
    # at the ground truth for faces whose plane crosses z at negative c. True reproduces it.
    official_plane_offset: bool = False


@dataclass
class OptimConfig:
    lr: float = _field(1e-4, above=0.0)
    # RAdam's (β1, β2). Its variance rectifier scales the step by r_t, which at β2 = 0.999 is 0.15
    # at step 50, 0.37 at step 300 and 0.65 at step 1000: a built-in warm-up of ~2000 steps that
    # the official 225k steps never notice and a CPU budget of a few thousand steps does.
    betas: list[float] = _field(factory=lambda: [0.95, 0.999], low=0.0, high=0.9999)
    warmup_steps: int = _field(1000, low=0)
    warmup_factor: float = _field(0.001, above=0.0, high=1.0)
    anneal_start: float = _field(0.72, low=0.0, high=1.0)
    grad_clip: float = _field(5.0, above=0.0)
    lookahead_steps: int = _field(6, low=1)
    lookahead_alpha: float = _field(0.5, above=0.0, high=1.0)
    gradient_centralization: bool = True
    # parameter-name prefixes whose gradients skip centralisation (all others keep it)
    gradient_centralization_exclude: list[str] = _field(factory=list)


@dataclass
class TrainConfig:
    steps: int = _field(225_000, low=1)
    batch_size: int = _field(16, low=2)  # BatchNorm after the point max needs 2
    out_dir: str = "runs/experiment"
    checkpoint_every: int = _field(15_000, low=1)
    log_every: int = _field(50, low=1)
    device: str = "auto"                   # auto | cpu | cuda | cuda:N
    threads: int | None = _field(None, low=1)            # torch intra-op threads (default: cores minus loader workers)
    amp: str | None = _field(None, choices=("bf16", "fp16"))                # None | "bf16" | "fp16" (GPU only)
    tensorboard: bool = True
    # Recompute the BatchNorm running statistics with the final weights over this many training
    # batches before the last checkpoint ("precise BN"). Short runs with large steps otherwise
    # evaluate with statistics that lag far behind the weights; the paper schedule needs none.
    precise_bn_batches: int = _field(0, low=0)
    # Deterministic kernels during the training step (torch.use_deterministic_algorithms). On CPU
    # with more than one thread, the backward of a gather (index_put_ with accumulation) otherwise
    # adds with float atomics in thread order: two identical runs differed by 3.6e-7 after 8 steps.
    deterministic: bool = True


@dataclass
class EvalConfig:
    every: int = _field(0, low=0)                        # validation every N steps (0: never during training)
    split: str = "real_test"
    detections: str | None = None          # detection-results folder; None: ground-truth masks
    max_frames: int | None = _field(None, low=1)
    seed: int = 1677483078                 # the official REAL275 evaluation seed
    # The learning curve (hspose.engine.hooks.LearningCurve): every curve_every steps, median
    # axis and translation errors on curve_samples fixed items of the synthetic/REAL275 test list,
    # or of curve_list (a list file relative to data.root, e.g. held-out training scenes).
    curve_every: int = _field(0, low=0)
    curve_samples: int = _field(64, low=1)
    curve_list: str | None = None


@dataclass
class ExperimentConfig:
    name: str = "experiment"
    seed: int = 1677330429                 # the official training seed
    model: dict[str, Any] = field(default_factory=lambda: {"preset": "D0"})
    data: DataConfig = field(default_factory=DataConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


def _type_ok(value: Any, annotation: Any) -> bool:
    origin = typing.get_origin(annotation)
    if annotation is Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, a) for a in typing.get_args(annotation))
    if annotation is type(None):
        return value is None
    if origin in (list, tuple):
        return isinstance(value, (list, tuple))
    if origin is dict:
        return isinstance(value, dict)
    if annotation is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, annotation)


def _build(cls, data: dict, where: str):
    if not isinstance(data, dict):
        raise ValueError(f"{where or 'config'} must be a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    metadata = {f.name: f.metadata for f in dataclasses.fields(cls)}
    names = set(metadata)
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown key(s) {', '.join(where + k for k in unknown)}; valid keys: "
                         f"{', '.join(sorted(names))}")
    values = {}
    for name, value in data.items():
        annotation = hints[name]
        if dataclasses.is_dataclass(annotation):
            values[name] = _build(annotation, value, f"{where}{name}.")
            continue
        if not _type_ok(value, annotation):
            raise ValueError(f"{where}{name} must be {getattr(annotation, '__name__', annotation)}, got {value!r}")
        if annotation is float and isinstance(value, int):
            value = float(value)
        _check_range(f"{where}{name}", value, metadata[name])
        values[name] = value
    return cls(**values)


def config_to_dict(config: ExperimentConfig) -> dict:
    return dataclasses.asdict(config)


def _parse_value(text: str) -> Any:
    value = yaml.safe_load(text) if text != "" else ""
    if isinstance(value, str):
        try:  # YAML 1.1 reads "3e-4" as a string; a number is what anyone typing it means
            return float(value)
        except ValueError:
            pass
    return value


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """``["train.steps=100", "model.preset=E0"]`` applied to a nested dict (YAML value syntax)."""
    for item in overrides or []:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not key=value")
        key, text = item.split("=", 1)
        parts = key.strip().split(".")
        node = data
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {key!r}: {part!r} is not a section")
        node[parts[-1]] = _parse_value(text)
    return data


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> ExperimentConfig:
    """Read a YAML experiment file (or the defaults when ``path`` is None) and apply overrides."""
    data: dict = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"config file not found: {path}")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as error:
            raise ValueError(f"{path}: invalid YAML: {error}") from error
    data = apply_overrides(data, overrides or [])
    config = _build(ExperimentConfig, data, "")
    model_config(config)       # validate the model section now, not at the first step
    LossWeights(**config.loss.weights)
    return config


def model_config(config: ExperimentConfig) -> HSPoseConfig:
    """The network configuration: ``model: {preset: D0, <HSPoseConfig field>: value, ...}``."""
    section = dict(config.model)
    preset = section.pop("preset", "D0")
    valid = {f.name for f in dataclasses.fields(HSPoseConfig)}
    unknown = sorted(set(section) - valid)
    if unknown:
        raise ValueError(f"unknown key(s) {', '.join('model.' + k for k in unknown)}; valid keys: preset, "
                         f"{', '.join(sorted(valid))}")
    section = {k: tuple(v) if isinstance(v, list) else v for k, v in section.items()}
    return HSPoseConfig.preset(preset, **section)


def save_config(config: ExperimentConfig, path: str | Path) -> None:
    """The config as YAML, written atomically."""
    from hspose.fileio import atomic_write_text

    atomic_write_text(path, yaml.safe_dump(config_to_dict(config), sort_keys=False))
