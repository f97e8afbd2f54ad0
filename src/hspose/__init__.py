"""hspose: HS-Pose (CVPR 2023) category-level 6D object pose and size estimation.

Zheng, Wang, Sun, Navab, Busam, Tombari, "HS-Pose: Hybrid Scope Feature Extraction for
Category-level Object Pose Estimation", CVPR 2023.
"""

import os

# libgomp reads this once, when torch loads its OpenMP runtime; on 2 shared cores its default
# spin-waiting alone makes a 2-thread forward ~10x slower. setdefault keeps a user's choice.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

__all__ = ["HSPose", "HSPoseConfig", "PoseEstimator", "__version__"]


def __getattr__(name):
    # Lazy exports: `import hspose` stays cheap for the CLI and for data-only users.
    if name in ("HSPose", "HSPoseConfig"):
        from hspose.model import hspose as _model

        return getattr(_model, name)
    if name == "PoseEstimator":
        from hspose.inference import PoseEstimator

        return PoseEstimator
    raise AttributeError(f"module 'hspose' has no attribute {name!r}")
