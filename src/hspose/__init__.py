"""hspose: HS-Pose (CVPR 2023) category-level 6D object pose and size estimation.

Zheng, Wang, Sun, Navab, Busam, Tombari, "HS-Pose: Hybrid Scope Feature Extraction for
Category-level Object Pose Estimation", CVPR 2023.

Importing hspose changes no process-wide setting (environment, thread count, allocator); the
command line applies its own at start, and :mod:`hspose.process` offers them as explicit calls.
"""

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
