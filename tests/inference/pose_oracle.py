"""An oracle "network" for end-to-end pose tests: the HS-Pose heads replaced by modules that return
each object's true normalised pose, so that everything around the network (back-projection,
crop, sampling, centring, de-normalisation, the pose returned) can be checked against known poses.

The oracle knows, per category, the object's true rotation and box extents (one object per
category in a scene), as a perfectly trained network would recognise them. It does *not* know
where the cloud was centred: like the real heads, it sees only the centred cloud, and it finds
the box centre in that frame by fitting the known box to the points (each point on its nearest
face, least squares, a few rounds). So a wrong back-projection or centring moves the cloud and
the translation it gives back, as it would for a trained network.

Its heads speak the network's representation: the y-axis and x-axis heads return
[confidence logit, axis (3)] (the rotation's columns 1 and 0), the translation/size head
[translation residual to the cloud centroid (3), size residual to the category mean (3)].
"""

import numpy as np
import torch
import torch.nn.functional as F
from inference_helpers import SMALL, render_boxes, rotation_about
from torch import nn

from hspose import HSPose, HSPoseConfig
from hspose.categories import category_id, mean_size_table

# A confident logit: sigmoid(12) is 1 - 6e-6, so the axes are combined with equal weights.
CONFIDENCE_LOGIT = 12.0
FIT_ROUNDS = 8


def _category(one_hot: torch.Tensor) -> torch.Tensor:
    return one_hot.argmax(dim=-1)


class _AxisHead(nn.Module):
    def __init__(self, rotations: torch.Tensor, column: int):
        super().__init__()
        self.register_buffer("axes", rotations[:, :, column].clone())

    def forward(self, parts):
        axis = self.axes[_category(parts[-1])]
        logit = torch.full_like(axis[:, :1], CONFIDENCE_LOGIT)
        return torch.cat([logit, axis], dim=-1)


class _TranslationSizeHead(nn.Module):
    def __init__(self, rotations: torch.Tensor, extents: torch.Tensor, mean_size: torch.Tensor):
        super().__init__()
        self.register_buffer("rotations", rotations.clone())
        self.register_buffer("extents", extents.clone())
        self.register_buffer("mean_size", mean_size.clone())

    def forward(self, parts):
        centred = parts[-1]
        category = _category(parts[-2])
        rotation, extents = self.rotations[category], self.extents[category]
        half = (extents / 2).unsqueeze(1)
        local = centred @ rotation  # (B, N, 3): R^T p, the cloud in box axes (still centred)
        # Start from the middle of the cloud's extent along each box axis, then fit: every point
        # lies on the face it is nearest to, |local_k - centre_k| = half_k for that face's axis k.
        centre = (local.amax(dim=1) + local.amin(dim=1)) / 2
        for _ in range(FIT_ROUNDS):
            offset = local - centre.unsqueeze(1)
            gap = (half - offset.abs()).abs()
            on_face = F.one_hot(gap.argmin(dim=-1), 3).to(local.dtype)
            count = on_face.sum(dim=1)
            estimate = (on_face * (local - torch.sign(offset) * half)).sum(dim=1) / count.clamp(min=1)
            centre = torch.where(count > 0, estimate, centre)
        translation_residual = (rotation @ centre.unsqueeze(-1)).squeeze(-1)
        return torch.cat([translation_residual, extents - self.mean_size[category]], dim=-1)


def oracle_model(objects, preset: str = "D0") -> HSPose:
    """A small HSPose whose three pose heads are the oracle for ``objects`` (one per category):
    [(category name, rotation (3, 3), centre (3,), extents (3,))]."""
    model = HSPose(HSPoseConfig.preset(preset, **SMALL)).eval()
    count = model.config.num_categories
    rotations = torch.eye(3, dtype=torch.float32).repeat(count, 1, 1)
    extents = torch.full((count, 3), 0.1)
    seen = set()
    for name, rotation, _, size in objects:
        index = category_id(name)
        if index in seen:
            raise ValueError(f"the oracle needs one object per category; {name} repeats")
        seen.add(index)
        rotations[index] = torch.as_tensor(rotation, dtype=torch.float32)
        extents[index] = torch.as_tensor(size, dtype=torch.float32)
    mean_size = torch.from_numpy(mean_size_table(model.config.mean_size_source))
    model.rot_y_head = _AxisHead(rotations, 1)
    model.rot_x_head = _AxisHead(rotations, 0)
    model.ts_head = _TranslationSizeHead(rotations, extents, mean_size)
    return model.eval()


def facing(view_in_box_axes, angle_about_view=0.0):
    """A rotation R (box → camera) under which the camera looks at the box along the box-frame
    direction ``view_in_box_axes`` (so the faces with those normals' signs are visible), turned by
    ``angle_about_view`` radians about the viewing ray (here the camera z axis)."""
    v = np.asarray(view_in_box_axes, dtype=np.float64)
    v = v / np.linalg.norm(v)
    # R maps v (box frame) to +z (camera frame, towards the scene): rotate v onto z.
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(v, z)
    angle = np.arccos(np.clip(v @ z, -1, 1))
    base = rotation_about(axis, angle) if np.linalg.norm(axis) > 1e-12 else np.eye(3)
    return rotation_about(z, angle_about_view) @ base


# Six boxes, one per category, seen from a direction with three visible faces (so the oracle's
# fit has a face on every axis), apart from each other (no occlusion), 0.6-0.9 m away. The
# boxes' rotation is chosen for the view through each centre (the ray is not the optical axis).
def _object(name, centre, extents, view, turn):
    centre = np.asarray(centre, dtype=np.float64)
    ray = centre / np.linalg.norm(centre)
    # Rotate the "looking along +z" pose so that the box is seen along the actual ray.
    to_ray = rotation_about(np.cross([0.0, 0.0, 1.0], ray), np.arccos(ray[2]))
    return (name, to_ray @ facing(view, turn), tuple(centre), tuple(extents))


KNOWN_OBJECTS = [
    _object("bottle", (-0.20, -0.08, 0.80), (0.07, 0.21, 0.07), (0.6, -0.5, 0.6), 0.4),
    _object("bowl", (0.00, -0.10, 0.70), (0.16, 0.07, 0.16), (-0.5, 0.7, 0.5), 1.1),
    _object("camera", (0.19, -0.07, 0.85), (0.12, 0.09, 0.10), (0.5, 0.6, -0.6), -0.7),
    _object("can", (-0.17, 0.10, 0.75), (0.07, 0.12, 0.07), (-0.6, -0.6, -0.5), 2.0),
    _object("laptop", (0.02, 0.11, 0.90), (0.30, 0.03, 0.22), (0.4, 0.8, 0.45), -0.3),
    _object("mug", (0.21, 0.10, 0.72), (0.12, 0.09, 0.09), (0.6, -0.55, -0.6), 0.9),
]


def known_scene(objects=KNOWN_OBJECTS):
    depth, masks = render_boxes(objects)
    return {"depth": depth, "masks": masks, "categories": [o[0] for o in objects], "objects": objects}


def rotation_error_deg(a, b) -> float:
    cosine = (np.trace(np.asarray(a).T @ np.asarray(b)) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))
