"""The HS-Pose network: encoder, heads, pose assembly, official-checkpoint conversion."""

from hspose.model.encoder import EncoderFeatures, HSEncoder
from hspose.model.hspose import PRESETS, HSPose, HSPoseConfig, assemble_rotation
from hspose.model.neighborhoods import Neighborhoods

__all__ = ["EncoderFeatures", "HSEncoder", "HSPose", "HSPoseConfig", "Neighborhoods", "PRESETS", "assemble_rotation"]
