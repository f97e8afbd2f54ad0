"""Experiment configuration: dataclasses validated from YAML, with ``--set a.b=value`` overrides.

An unknown key is an error that lists the valid keys, and so is a value of the wrong type; the
resolved configuration is saved with every checkpoint and at the top of the training log.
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


@dataclass
class DataConfig:
    root: str = "data/synthetic"
    # "Real" (REAL275 or the synthetic set), "CAMERA", or both for CAMERA+Real mixing.
    sources: list[str] = field(default_factory=lambda: ["Real"])
    camera_fraction: float = 0.75          # CAMERA+Real: probability a sample comes from CAMERA
    num_points: int = 1028
    workers: int = 2
    mean_size_source: str = "real"
    handle_visibility: str = "auto"
    mask_noise_p: float = 0.5
    min_points: int = 50
    # CAMERA depth: "plain" _depth.png (foreground only, what HS-Pose uses) or "composed"
    # (camera_full_depths/<split>/<folder>/<frame>_composed.png, objects over the real background).
    camera_depth: str = "plain"


@dataclass
class AugmentConfig:
    p_box: float = 0.3
    p_pose: float = 0.3
    p_cage: float = 0.3
    p_stretch: float = 0.2


@dataclass
class LossConfig:
    weights: dict[str, float] = field(default_factory=dict)  # overrides of LossWeights fields
    # The official plane fit returns an unsigned plane offset, so the vote t/s terms are not zero
    # at the ground truth for faces whose plane crosses z at negative c. True reproduces it.
    official_plane_offset: bool = False


@dataclass
class OptimConfig:
    lr: float = 1e-4
    warmup_steps: int = 1000
    warmup_factor: float = 0.001
    anneal_start: float = 0.72
    grad_clip: float = 5.0
    lookahead_steps: int = 6
    lookahead_alpha: float = 0.5
    gradient_centralization: bool = True


@dataclass
class TrainConfig:
    steps: int = 225_000
    batch_size: int = 16
    out_dir: str = "runs/experiment"
    checkpoint_every: int = 15_000
    log_every: int = 50
    device: str = "auto"                   # auto | cpu | cuda | cuda:N
    threads: int | None = None             # torch intra-op threads (default: cores minus loader workers)
    amp: str | None = None                 # None | "bf16" | "fp16" (GPU only)
    tensorboard: bool = True
    # Recompute the BatchNorm running statistics with the final weights over this many training
    # batches before the last checkpoint ("precise BN"). Short runs with large steps otherwise
    # evaluate with statistics that lag far behind the weights; the paper schedule needs none.
    precise_bn_batches: int = 0


@dataclass
class EvalConfig:
    every: int = 0                         # validation every N steps (0: never during training)
    split: str = "real_test"
    detections: str | None = None          # detection-results folder; None: ground-truth masks
    max_frames: int | None = None
    seed: int = 1677483078                 # the official REAL275 evaluation seed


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
    names = {f.name for f in dataclasses.fields(cls)}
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
    Path(path).write_text(yaml.safe_dump(config_to_dict(config), sort_keys=False))
