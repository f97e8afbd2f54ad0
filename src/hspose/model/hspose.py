"""HS-Pose: the HS-encoder, the rotation / translation-size heads and the training-only
reconstruction and box-face branches, with pose assembly (HS-Pose §3, GPV-Pose §3).

    points ─ centre ─ HSEncoder ─┬─ [feat, one-hot] ─ rot_y_head, rot_x_head ─ axes + confidences ─┐
                                 ├─ [feat, one-hot, xyz] ─ ts_head ─ translation, size residual ───┼─ R, t, s
                                 └─ (training / return_aux) point_mlp ─ recon_head, box_face_head

Every row of the paper's ablation table is a preset of :class:`HSPoseConfig`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hspose.categories import NUM_CATEGORIES, SYMMETRIC_AT_TEST, mean_size_table
from hspose.geometry.rotation import orthogonalize_axes, rotation_from_axes
from hspose.model.encoder import HSEncoder
from hspose.model.heads import BoxFaceHead, PointMLP, PooledRegressionHead, ReconstructionHead
from hspose.ops import accelerator
from hspose.ops.graph import cloud_centroid
from hspose.structures import AuxOutput, PoseOutput

__all__ = ["HSPoseConfig", "HSPose", "PRESETS", "assemble_rotation", "one_hot_category"]


@dataclass(frozen=True)
class HSPoseConfig:
    """Network configuration; the defaults are the paper's full model D0 (10 neighbours)."""

    num_categories: int = NUM_CATEGORIES
    encoder_channels: tuple[int, int, int, int, int] = (128, 128, 256, 256, 512)
    num_supports: int = 7
    # HS-Pose averages over the 3D-GC supports; 3D-GCN / GPV-Pose (row A0) sum (docs/design.md §1.2).
    support_reduction: str = "mean"
    ste: bool = True
    receptive_field: str = "feature"      # "feature" = RF-F, "position" = RF-P
    context: str | None = "orl"           # None | "orl" | "avg" | "max"
    num_neighbors: int = 10               # receptive field (RF-F / RF-P) neighbours
    context_neighbors: int = 10           # ORL neighbours
    pool_rate: int = 4
    pool_neighbors: int = 4
    head_hidden: tuple[int, int, int] = (1024, 256, 256)
    head_dropout: float = 0.2
    # GPV-Pose's training-only branches (docs/design.md): the per-point MLP shared by the shape
    # reconstruction and box-face voting heads, and the box-face head's own hidden layers. The
    # defaults are the official widths; they are not narrowed with encoder_channels, so a narrow
    # network (the demo's) otherwise spends about a third of its training step in them.
    reconstruction_hidden: tuple[int, int, int] = (512, 512, 256)
    box_face_hidden: tuple[int, int, int] = (512, 256, 128)
    mean_size_source: str = "real"        # "real" (REAL275, CAMERA+Real) or "camera" (CAMERA-only)

    @property
    def feature_channels(self) -> int:
        """Per-point channels fed to the heads: encoder channels + one-hot (1286 by default)."""
        return sum(self.encoder_channels) + self.num_categories

    @classmethod
    def preset(cls, name: str, **overrides) -> HSPoseConfig:
        """A row of the paper's ablation table (A0 … E0), optionally with overridden fields."""
        key = name.upper()
        if key not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
        return dataclasses.replace(cls(**PRESETS[key]), **overrides)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping) -> HSPoseConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown HSPoseConfig keys {sorted(unknown)}; valid: {sorted(names)}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**values)


_GPV = dict(support_reduction="sum", ste=False, receptive_field="position", context=None)
_HS = dict(support_reduction="mean")
PRESETS: dict[str, dict] = {
    "A0": _GPV,                                                                   # GPV-Pose baseline
    "B0": {**_HS, "ste": True, "receptive_field": "position", "context": None},   # + STE
    "B1": {**_HS, "ste": False, "receptive_field": "feature", "context": None},   # + RF-F
    "B2": {**_HS, "ste": True, "receptive_field": "feature", "context": None},    # + STE + RF-F
    "C0": {**_HS, "ste": True, "receptive_field": "feature", "context": "avg"},   # + average-pool context
    "C1": {**_HS, "ste": True, "receptive_field": "feature", "context": "max"},   # + max-pool context
    "D0": {**_HS, "ste": True, "receptive_field": "feature", "context": "orl"},   # full HS-Pose
    "E0": {**_HS, "ste": True, "receptive_field": "feature", "context": "orl",
           "num_neighbors": 20, "context_neighbors": 20},                         # released configuration
}


def one_hot_category(category: Tensor, num_categories: int, dtype: torch.dtype) -> Tensor:
    """(B,) ids → (B, num_categories) one-hot of ``dtype``; an out-of-range id gives a zero row.

    A comparison with the id range, not ``F.one_hot``, which reads the ids' range on the host.
    """
    ids = torch.arange(num_categories, device=category.device)
    return (category.unsqueeze(-1) == ids).to(dtype)


def assemble_rotation(axis_y: Tensor, axis_x: Tensor, conf_y: Tensor, conf_x: Tensor,
                      symmetric: Tensor) -> Tensor:
    """R from the two axes: confidence-weighted orthogonalisation, y kept exactly where ``symmetric``."""
    conf_x = torch.where(symmetric, torch.zeros_like(conf_x), conf_x)
    y, x = orthogonalize_axes(axis_y, axis_x, conf_y, conf_x)
    return rotation_from_axes(y, x)


class HSPose(nn.Module):
    def __init__(self, config: HSPoseConfig | None = None):
        super().__init__()
        self.config = config = config or HSPoseConfig()
        self.encoder = HSEncoder(
            channels=config.encoder_channels, num_neighbors=config.num_neighbors,
            context_neighbors=config.context_neighbors, num_supports=config.num_supports,
            support_reduction=config.support_reduction, ste=config.ste,
            receptive_field=config.receptive_field, context=config.context,
            pool_rate=config.pool_rate, pool_neighbors=config.pool_neighbors,
        )
        # The heads read [encoder parts, one-hot] (+ centred xyz for ts), each part at its own
        # resolution (EncoderFeatures.parts owns the order).
        feat = (*self.encoder.part_channels(), config.num_categories)
        head = dict(hidden=config.head_hidden, dropout=config.head_dropout)
        self.rot_y_head = PooledRegressionHead(feat, 4, **head)
        self.rot_x_head = PooledRegressionHead(feat, 4, **head)
        self.ts_head = PooledRegressionHead((*feat, 3), 6, **head)
        # Start near the prior "centre = centroid of the cloud, size = category mean": residuals
        # begin at ~mm instead of ±0.3 m. Ranger's gradient centralisation removes the
        # uniform-shift direction of a layer fed by ReLU outputs, so a random initial offset
        # decays only through the bias (the official default init leaves that to its 225k
        # steps). Scaled, not zeroed, so every layer below still gets a gradient at step 0.
        with torch.no_grad():
            self.ts_head.conv4.weight.mul_(0.01)
            self.ts_head.conv4.bias.zero_()
        # Training-only branches: always built, so train and eval share one set of parameters.
        reconstruction = config.reconstruction_hidden[-1]
        self.point_mlp = PointMLP(feat, config.reconstruction_hidden)
        self.recon_head = ReconstructionHead(reconstruction, reconstruction // 2)
        self.box_face_head = BoxFaceHead(config.encoder_channels[-1], reconstruction, config.box_face_hidden)
        self.register_buffer("mean_size", torch.from_numpy(mean_size_table(config.mean_size_source)),
                             persistent=False)
        symmetric = torch.zeros(config.num_categories, dtype=torch.bool)
        symmetric[list(SYMMETRIC_AT_TEST)] = True
        self.register_buffer("symmetric", symmetric, persistent=False)

    # ------------------------------------------------------------------ checks
    def _check_inputs(self, points: Tensor, category: Tensor) -> None:
        if not isinstance(points, Tensor) or points.dim() != 3 or points.shape[-1] != 3:
            shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
            raise ValueError(f"points must be a (B, N, 3) tensor, got {shape}")
        if not points.is_floating_point():
            raise ValueError(f"points must be floating point, got {points.dtype}")
        if not isinstance(category, Tensor) or category.shape != points.shape[:1]:
            shape = tuple(category.shape) if isinstance(category, Tensor) else type(category).__name__
            raise ValueError(f"category must be a (B,) tensor matching points' batch {points.shape[0]}, got {shape}")
        if category.dtype not in (torch.int64, torch.int32):
            raise ValueError(f"category must be int64 (0-based ids), got {category.dtype}")
        if points.shape[0] == 0:
            raise ValueError("empty batch")
        minimum = self.encoder.min_points()
        if points.shape[1] < minimum:
            raise ValueError(f"need at least {minimum} points for neighbour counts {self.config.num_neighbors}/"
                             f"{self.config.context_neighbors} at every level, got N={points.shape[1]}")
        if self.training and points.shape[0] < 2:
            raise ValueError("training needs a batch of at least 2 (BatchNorm after the point max)")
        last = self.config.num_categories - 1
        valid_category = (category >= 0) & (category <= last)
        if accelerator.device_checks(points):
            # On the device, without waiting for it: a bad value stops the next synchronisation.
            torch._assert_async(valid_category.all() & torch.isfinite(points).all(),
                                f"category ids must be in 0..{last} and points finite")
            return
        if not valid_category.all():
            raise ValueError(f"category ids must be in 0..{last}, got {category.tolist()}")
        if not torch.isfinite(points).all():
            raise ValueError("points contain NaN or inf")

    # ------------------------------------------------------------------ features
    def point_features(self, points: Tensor, category: Tensor, generator: torch.Generator | None = None,
                       neighbors: Mapping[str, Tensor] | None = None) -> Tensor:
        """(B, N, 1286) per-point feature fed to the heads (for inspection and parity checks)."""
        self._check_inputs(points, category)
        enc = self.encoder(points - cloud_centroid(points), generator, neighbors)
        one_hot = one_hot_category(category, self.config.num_categories, points.dtype)
        return torch.cat([enc.per_point(), one_hot.unsqueeze(1).expand(-1, points.shape[1], -1)], -1)

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        points: Tensor,
        category: Tensor,
        generator: torch.Generator | None = None,
        return_aux: bool = False,
        neighbors: Mapping[str, Tensor] | None = None,
    ) -> PoseOutput:
        """Estimate pose and size.

        Args:
            points: (B, N, 3) float, camera frame, metres (N = 1028 in the paper).
            category: (B,) int64, 0-based (bottle 0, bowl 1, camera 2, can 3, laptop 4, mug 5).
            generator: drives the random pooling keep-sets (random at inference too, as official).
            return_aux: also run the training-only branches outside training mode.
            neighbors: optional injected neighbour indices (see :meth:`HSEncoder.forward`).
        """
        self._check_inputs(points, category)
        category = category.long()
        centroid = cloud_centroid(points)
        centred = points - centroid
        enc = self.encoder(centred, generator, neighbors)
        with_aux = self.training or return_aux
        # [feat, one-hot]: the one-hot is per object, so its product is a column pick per sample.
        parts = [*enc.parts(), one_hot_category(category, self.config.num_categories, points.dtype)]

        rot_y = self.rot_y_head(parts)
        rot_x = self.rot_x_head(parts)
        ts = self.ts_head([*parts, centred])
        # The official normalisation carries +1e-6, so the axes are unit only to O(1e-6).
        axis_y = rot_y[:, 1:4] / (rot_y[:, 1:4].norm(dim=-1, keepdim=True) + 1e-6)
        axis_x = rot_x[:, 1:4] / (rot_x[:, 1:4].norm(dim=-1, keepdim=True) + 1e-6)
        conf_y, conf_x = torch.sigmoid(rot_y[:, 0]), torch.sigmoid(rot_x[:, 0])
        # Translation is a residual to the centroid of the input cloud (the encoder never sees it).
        translation = ts[:, 0:3] + centroid.squeeze(1)
        size_residual = ts[:, 3:6]
        size = size_residual + self.mean_size[category]
        rotation = assemble_rotation(axis_y, axis_x, conf_y, conf_x, self.symmetric[category])

        aux = None
        if with_aux:
            point = self.point_mlp(parts)
            recon = self.recon_head(point) + centroid
            face = self.box_face_head(enc.global_feature, point, centred)
            b, n, _ = face.shape
            aux = AuxOutput(
                recon=recon,
                face_normal=F.normalize(face[..., :18].reshape(b, n, 6, 3), dim=-1, eps=1e-12),
                face_distance=face[..., 18:24],
                face_confidence=torch.sigmoid(face[..., 24:30]),
            )
        return PoseOutput(axis_y=axis_y, axis_x=axis_x, conf_y=conf_y, conf_x=conf_x, translation=translation,
                          size_residual=size_residual, size=size, rotation=rotation, aux=aux)
