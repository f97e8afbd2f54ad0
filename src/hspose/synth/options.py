"""Every knob of the synthetic-data generator, with its checks (documented in docs/synthetic-data.md)."""

from __future__ import annotations

import dataclasses

from .detections import DetectionOptions
from .sensor import SensorOptions

__all__ = ["SynthOptions"]


@dataclasses.dataclass(frozen=True)
class SynthOptions:
    """Every knob of the generator (documented in docs/synthetic-data.md)."""

    frames_per_scene: int = 20
    train_instances: int = 8
    test_instances: int = 3
    distractor_models: int = 12
    min_objects: int = 3
    max_objects: int = 6
    max_distractors: int = 2
    tilt_prob: float = 0.12
    lying_prob: float = 0.12
    distance: tuple[float, float] = (0.4, 1.5)
    elevation_deg: tuple[float, float] = (20.0, 75.0)
    width: int = 640
    height: int = 480
    backend: str = "embree"
    noise: bool = True
    axial_noise: bool = True
    disparity_quantization: bool = True
    grazing_dropout: bool = True
    edge_artifacts: bool = True
    holes: bool = True
    outlier_ratio: float = 0.0
    miss_rate: float = 0.04
    confusion_rate: float = 0.03
    false_positives: float = 0.25
    handle_min_pixels: int = 20
    png_compression: int = 1

    def validate(self) -> None:
        if self.frames_per_scene < 1:
            raise ValueError(f"frames_per_scene must be >= 1, got {self.frames_per_scene}")
        if self.train_instances < 1 or self.test_instances < 1:
            raise ValueError("train_instances and test_instances must be >= 1")
        if not 1 <= self.min_objects <= self.max_objects:
            raise ValueError(
                f"need 1 <= min_objects <= max_objects, got {self.min_objects}, {self.max_objects}"
            )
        if not 0.0 <= self.outlier_ratio <= 10.0:
            raise ValueError(f"outlier_ratio must be in [0, 10], got {self.outlier_ratio}")
        if self.width < 32 or self.height < 24:
            raise ValueError(f"image size {self.width}x{self.height} is too small")
        if self.backend not in ("embree", "numpy"):
            raise ValueError(f"backend must be 'embree' or 'numpy', got {self.backend!r}")
        if not 0 <= self.png_compression <= 9:
            raise ValueError(f"png_compression must be a zlib level in 0..9, got {self.png_compression}")

    def sensor(self) -> SensorOptions:
        if not self.noise:
            return SensorOptions.off()
        return SensorOptions(
            self.axial_noise,
            self.disparity_quantization,
            self.grazing_dropout,
            self.edge_artifacts,
            self.holes,
        )

    def detection(self) -> DetectionOptions:
        return DetectionOptions(
            miss_rate=self.miss_rate,
            confusion_rate=self.confusion_rate,
            false_positives=self.false_positives,
            outlier_ratio=self.outlier_ratio,
        )
