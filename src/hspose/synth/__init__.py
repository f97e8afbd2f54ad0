"""hspose.synth: a seeded generator of synthetic data in the REAL275 (NOCS) on-disk format.

``generate_dataset(out_dir, train_frames, test_frames, seed)`` writes colour/depth/mask/coord
frames, meta files, object models, NOCS ground-truth pickles, Mask R-CNN-like detection results
and the generator's own truth labels; see docs/synthetic-data.md.
"""

from .generate import FrameMaker, SynthOptions, frame_prefix, generate_dataset
from .meshes import InstanceModel, build_pool, make_category_mesh, make_distractor_mesh
from .render import render
from .scene import INTRINSICS, Intrinsics
from .sensor import SensorOptions, apply_sensor

__all__ = [
    "generate_dataset",
    "SynthOptions",
    "FrameMaker",
    "frame_prefix",
    "InstanceModel",
    "build_pool",
    "make_category_mesh",
    "make_distractor_mesh",
    "render",
    "INTRINSICS",
    "Intrinsics",
    "SensorOptions",
    "apply_sensor",
]
