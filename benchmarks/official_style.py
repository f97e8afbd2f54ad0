"""A literal re-implementation of the official forward (inference and training), as the speed baseline.

It follows docs/design.md §1 and §5 operation by operation, with the official cost
structure: every kNN recomputed where the official code recomputes it (14 searches), the full
(B, N, k, S·C) tensors materialised, all heads run at full resolution on the 1286-channel
feature, and BatchNorm on (B, C, N) transposes. Gradient mode is the caller's: the benchmarks run
the inference baseline under ``torch.no_grad()`` as a user of the official code would (the
official evaluation script itself leaves autograd on). :func:`official_train_forward` adds the
three training-only branches (``conv1d_block``, ``recon_head``, ``face_head``) at full
resolution, as the official ``FaceRecon`` runs them in training, and returns a
:class:`hspose.structures.PoseOutput`, so the same criterion and backward apply to both.
It reads the weights of an hspose model, so both compute the same function;
``benchmarks/bench_inference.py`` and ``bench_train.py`` check that before timing.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from hspose.model.hspose import HSPose
from hspose.structures import AuxOutput, PoseOutput


def _knn(x, k):
    inner = -2 * torch.matmul(x, x.transpose(2, 1))
    quadratic = torch.sum(x ** 2, dim=2, keepdim=True)
    distance = inner + quadratic + quadratic.transpose(2, 1)
    return torch.topk(distance, k=k + 1, dim=-1, largest=False)[1][:, :, 1:]


def _nearest(target, source):
    inner = torch.bmm(target, source.transpose(1, 2))
    distance = (torch.sum(source ** 2, dim=2).unsqueeze(1) + torch.sum(target ** 2, dim=2).unsqueeze(2)
                - 2 * inner)
    return torch.topk(distance, k=1, dim=-1, largest=False)[1]


def _gather(tensor, index):
    b, n, k = index.shape
    offset = torch.arange(b, device=index.device).view(-1, 1, 1) * tensor.shape[1]
    flat = (index + offset).reshape(-1)
    return tensor.reshape(b * tensor.shape[1], -1)[flat].view(b, n, k, -1)


def _directions(points, index):
    return F.normalize(_gather(points, index) - points.unsqueeze(2), dim=-1)


def _graph_conv(layer, points, features, index, reduction):
    gc = layer.graph_conv
    c, s = gc.out_channels, gc.num_supports
    b, n, k = index.shape
    theta = F.relu(_directions(points, index) @ F.normalize(gc.directions, dim=0))
    if features is None:
        act = theta
        center = 0
    else:
        g = features @ gc.weights + gc.bias
        center, support = g[..., :c], g[..., c:]
        act = theta * _gather(support, index)
    act = act.view(b, n, k, s, c).max(dim=2)[0]
    act = act.mean(dim=2) if reduction == "mean" else act.sum(dim=2)
    return center + act


def _conv1d(linear, x):  # x (B, C, N), official Conv1d with kernel 1
    return F.conv1d(x, linear.weight.unsqueeze(-1), linear.bias)


def _hs_layer(layer, points, features, k, reduction, receptive_field, context):
    if features is None:
        index = _knn(points, k)
        g = _graph_conv(layer, points, None, index, reduction)
        ste_input = points
    else:
        index = _knn(features if receptive_field == "feature" else points, k)
        g = _graph_conv(layer, points, features, index, reduction)
        ste_input = features
    if context is not None:
        if context == "orl":
            glob = _gather(g, _knn(points, k)).max(dim=2)[0].mean(dim=1, keepdim=True)
        elif context == "avg":
            glob = g.mean(dim=1, keepdim=True)
        else:
            glob = g.max(dim=1, keepdim=True)[0]
        cat = torch.cat([g, glob.repeat(1, g.shape[1], 1)], dim=2).transpose(1, 2)
        g = g + F.conv1d(cat, layer.context.linear.weight.unsqueeze(-1)).transpose(1, 2)
    if layer.ste is not None:
        g = g + F.conv1d(ste_input.transpose(1, 2), layer.ste.weight.unsqueeze(-1)).transpose(1, 2)
    return g


def _bn(bn, x):
    return bn(x.transpose(1, 2)).transpose(1, 2)


def _pool(points, features, keep):
    pooled = _gather(features, _knn(points, 4)).max(dim=2)[0]
    return points[:, keep], pooled[:, keep]


def _head(head, x):  # x (B, C, N)
    x = F.relu(head.bn1(_conv1d(head.conv1, x)))
    x = F.relu(head.bn2(_conv1d(head.conv2, x)))
    x = torch.max(x, 2, keepdim=True)[0]
    x = F.relu(head.bn3(_conv1d(head.conv3, x)))
    return _conv1d(head.conv4, head.dropout(x)).squeeze(2)


def _official_features(model: HSPose, points, category, generator):
    """The official encoder and feature concatenation: (feat (B, 1286, N), f_global (B, 512), centred, centroid)."""
    cfg = model.config
    enc = model.encoder
    red, rf, ctx = cfg.support_reduction, cfg.receptive_field, cfg.context
    k = cfg.num_neighbors
    centroid = points.mean(dim=1, keepdim=True)
    v = points - centroid
    fm0 = F.relu(_hs_layer(enc.conv0, v, None, k, red, rf, ctx))
    fm1 = F.relu(_bn(enc.bn1, _hs_layer(enc.conv1, v, fm0, k, red, rf, ctx)))
    keep1 = torch.randperm(v.shape[1], generator=generator)[: v.shape[1] // 4]
    v1, p1 = _pool(v, fm1, keep1)
    k1 = min(k, v1.shape[1] // 8)
    fm2 = F.relu(_bn(enc.bn2, _hs_layer(enc.conv2, v1, p1, k1, red, rf, ctx)))
    fm3 = F.relu(_bn(enc.bn3, _hs_layer(enc.conv3, v1, fm2, k1, red, rf, ctx)))
    keep2 = torch.randperm(v1.shape[1], generator=generator)[: v1.shape[1] // 4]
    v2, p2 = _pool(v1, fm3, keep2)
    fm4 = _hs_layer(enc.conv4, v2, p2, min(k, v2.shape[1] // 8), red, rf, ctx)
    nn1, nn2 = _nearest(v, v1), _nearest(v, v2)
    up2 = _gather(fm2, nn1).squeeze(2)
    up3 = _gather(fm3, nn1).squeeze(2)
    up4 = _gather(fm4, nn2).squeeze(2)
    one_hot = torch.zeros(points.shape[0], cfg.num_categories, device=points.device)
    one_hot = one_hot.scatter_(1, category.view(-1, 1), 1)
    one_hot = one_hot.unsqueeze(1).repeat(1, points.shape[1], 1)
    feat = torch.cat([fm0, fm1, up2, up3, up4, one_hot], dim=2).transpose(1, 2)
    return feat, fm4.max(dim=1)[0], v, centroid


def _pose(model: HSPose, feat, v, centroid, category):
    green = _head(model.rot_y_head, feat)
    red_out = _head(model.rot_x_head, feat)
    ts = _head(model.ts_head, torch.cat([feat, v.transpose(1, 2)], dim=1))
    axis_y = green[:, 1:] / (torch.norm(green[:, 1:], dim=1, keepdim=True) + 1e-6)
    axis_x = red_out[:, 1:] / (torch.norm(red_out[:, 1:], dim=1, keepdim=True) + 1e-6)
    conf_y, conf_x = torch.sigmoid(green[:, 0]), torch.sigmoid(red_out[:, 0])
    translation = ts[:, :3] + centroid.squeeze(1)
    size = ts[:, 3:] + model.mean_size[category]
    conf_x_eff = torch.where(model.symmetric[category], torch.zeros_like(conf_x), conf_x)
    rotation = _assemble(axis_y, axis_x, conf_y, conf_x_eff)
    return dict(axis_y=axis_y, axis_x=axis_x, conf_y=conf_y, conf_x=conf_x, translation=translation, size=size,
                size_residual=ts[:, 3:], rotation=rotation)


def official_forward(model: HSPose, points, category, generator):
    """Pose outputs (axis_y, axis_x, conf_y, conf_x, translation, size, rotation) the official way."""
    feat, _, v, centroid = _official_features(model, points, category, generator)
    return _pose(model, feat, v, centroid, category)


def _conv_bn_relu(linear, bn, x):  # x (B, C, N)
    return F.relu(bn(_conv1d(linear, x)))


def official_train_forward(model: HSPose, points, category, generator) -> PoseOutput:
    """The official training forward (``FaceRecon`` with its training heads, ``PoseNet9D``) as a PoseOutput."""
    feat, f_global, v, centroid = _official_features(model, points, category, generator)
    pose = _pose(model, feat, v, centroid, category)
    mlp = model.point_mlp
    x = feat
    for linear, norm in zip(mlp.linears, mlp.norms):
        x = _conv_bn_relu(linear, norm, x)  # conv1d_block: 1286 → 512 → 512 → 256
    recon = model.recon_head
    recon_out = _conv1d(recon.out, _conv_bn_relu(recon.mlp.linears[0], recon.mlp.norms[0], x))
    recon_out = recon_out.transpose(1, 2) + centroid
    face = model.box_face_head
    n = points.shape[1]
    face_in = torch.cat([f_global.unsqueeze(2).repeat(1, 1, n), x, v.transpose(1, 2)], dim=1)  # 771 channels
    for linear, norm in zip(face.mlp.linears, face.mlp.norms):
        face_in = _conv_bn_relu(linear, norm, face_in)
    face_out = _conv1d(face.out, face_in).transpose(1, 2)  # (B, N, 30)
    b = points.shape[0]
    aux = AuxOutput(
        recon=recon_out,
        face_normal=F.normalize(face_out[..., :18].reshape(b, n, 6, 3), dim=-1, eps=1e-12),
        face_distance=face_out[..., 18:24],
        face_confidence=torch.sigmoid(face_out[..., 24:30]),
    )
    return PoseOutput(axis_y=pose["axis_y"], axis_x=pose["axis_x"], conf_y=pose["conf_y"], conf_x=pose["conf_x"],
                      translation=pose["translation"], size_residual=pose["size_residual"], size=pose["size"],
                      rotation=pose["rotation"], aux=aux)


def _rodrigues(axis, angle):
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    c, s = torch.cos(angle), torch.sin(angle)
    t = 1 - c
    return torch.stack([
        torch.stack([t * x * x + c, t * x * y - s * z, t * x * z + s * y], -1),
        torch.stack([t * x * y + s * z, t * y * y + c, t * y * z - s * x], -1),
        torch.stack([t * x * z - s * y, t * y * z + s * x, t * z * z + c], -1)], 1)


def _assemble(g, r, cg, cr):
    axis = F.normalize(torch.cross(g, r, dim=1), dim=1, eps=1e-8)
    delta = torch.acos(torch.clamp((g * r).sum(1), -1 + 1e-6, 1 - 1e-6)) - math.pi / 2
    g2 = (_rodrigues(axis, delta * cr / (cg + cr)) @ g.unsqueeze(-1)).squeeze(-1)
    r2 = (_rodrigues(axis, -delta * cg / (cg + cr)) @ r.unsqueeze(-1)).squeeze(-1)
    y = F.normalize(g2, dim=1)
    z = F.normalize(torch.cross(r2, y, dim=1), dim=1)
    x = torch.cross(y, z, dim=1)
    return torch.stack([x, y, z], dim=2)
