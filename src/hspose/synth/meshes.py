"""Procedural object meshes for the six NOCS categories, distractors and the instance pools.

Every category mesh is built in the NOCS object frame: metres, y up, centred on its tight
axis-aligned box; bottles, bowls, cans and mug bodies are lathes about y; the mug handle points
to +x; the laptop hinge runs along x with the lid rising at the back (-z); the camera lens points
to +z. Sizes are drawn around the REAL275 category means with a log-normal spread.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from hspose.categories import CATEGORY_NAMES, mean_size_table

__all__ = [
    "InstanceModel",
    "make_category_mesh",
    "make_distractor_mesh",
    "build_pool",
    "DISTRACTOR_KINDS",
    "POOL_CODES",
]

DISTRACTOR_KINDS = ("box", "cylinder", "sphere", "blob")
POOL_CODES = {"train": 11, "test": 23, "distractor": 37}
_SECTIONS = 48

# Base colours (RGB 0..1) per category; each instance perturbs one of them.
_PALETTE = {
    "bottle": [(0.15, 0.35, 0.75), (0.8, 0.15, 0.1), (0.2, 0.6, 0.3), (0.9, 0.85, 0.8)],
    "bowl": [(0.9, 0.9, 0.88), (0.2, 0.3, 0.7), (0.55, 0.35, 0.2), (0.85, 0.75, 0.5)],
    "camera": [(0.08, 0.08, 0.08), (0.6, 0.6, 0.62), (0.25, 0.2, 0.18)],
    "can": [(0.85, 0.7, 0.1), (0.1, 0.55, 0.25), (0.75, 0.1, 0.1), (0.7, 0.7, 0.75)],
    "laptop": [(0.7, 0.7, 0.72), (0.15, 0.15, 0.17), (0.45, 0.45, 0.5)],
    "mug": [(0.95, 0.95, 0.93), (0.4, 0.2, 0.1), (0.1, 0.4, 0.6), (0.8, 0.3, 0.3)],
    "distractor": [(0.6, 0.5, 0.3), (0.3, 0.5, 0.6), (0.7, 0.4, 0.6), (0.5, 0.6, 0.3)],
}


@dataclass
class InstanceModel:
    """One object instance: its mesh in the object frame and the facts the writer needs.

    ``vertices`` (V, 3) float64 metres and ``faces`` (F, 3) int64, centred on the tight box;
    ``extents`` (3,) tight-box size x/y/z; ``category`` is the 0-based id or -1 for distractors.
    For mugs, ``body_axis_x`` is the x of the body's symmetry axis and ``handle_x_min`` the x
    beyond which a surface point belongs to the handle.
    """

    name: str
    category: int
    vertices: np.ndarray
    faces: np.ndarray
    color: np.ndarray
    body_axis_x: float = 0.0
    handle_x_min: float = np.inf
    extents: np.ndarray = field(init=False)
    triangles: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        self.extents = self.vertices.max(axis=0) - self.vertices.min(axis=0)
        self.triangles = self.vertices[self.faces].astype(np.float32)
        self.triangles.setflags(write=False)  # renderers cache acceleration structures built from it

    @property
    def is_watertight(self) -> bool:
        return bool(trimesh.Trimesh(self.vertices, self.faces, process=False).is_watertight)


def _lathe(profile: np.ndarray, sections: int = _SECTIONS) -> trimesh.Trimesh:
    """Revolve a closed (radius, height) profile whose ends sit on the axis, about y."""
    profile = np.asarray(profile, dtype=np.float64)
    keep = np.ones(len(profile), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(profile, axis=0), axis=1) > 1e-6  # repeated points break the seam
    profile = profile[keep]
    mesh = trimesh.creation.revolve(profile, sections=sections)
    # revolve turns about z with the profile's second column as z; y-up wants (x, z, -y).
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    return mesh


def _union(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return trimesh.boolean.union(meshes, engine="manifold")


def _difference(a: trimesh.Trimesh, b: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.boolean.difference([a, b], engine="manifold")


def _box(extents, centre) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(centre))


def _cylinder_z(radius, length, centre, sections=_SECTIONS) -> trimesh.Trimesh:
    return trimesh.creation.cylinder(
        radius=radius,
        height=length,
        sections=sections,
        transform=trimesh.transformations.translation_matrix(centre),
    )


def _cylinder_y(radius, length, centre, sections=_SECTIONS) -> trimesh.Trimesh:
    mesh = trimesh.creation.cylinder(radius=radius, height=length, sections=sections)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    mesh.apply_translation(centre)
    return mesh


def _spread(rng: np.random.Generator, mean: float, sigma: float) -> float:
    return float(mean * np.exp(rng.normal(0.0, sigma)))


def _bottle(rng, size):
    width, height = 0.5 * (size[0] + size[2]), size[1]
    radius = width / 2
    neck_r = radius * rng.uniform(0.22, 0.45)
    cap_r = neck_r * rng.uniform(1.0, 1.25)
    cap_h = height * rng.uniform(0.04, 0.1)
    neck_h = height * rng.uniform(0.04, 0.18)
    shoulder_h = height * rng.uniform(0.08, 0.25)
    body_h = height - cap_h - neck_h - shoulder_h
    bevel = radius * rng.uniform(0.05, 0.2)
    pts = [(0, 0), (radius - bevel, 0), (radius, bevel)]
    waist = rng.uniform(0.0, 0.08) if rng.random() < 0.4 else 0.0
    for t in np.linspace(0.15, 1.0, 6):
        pts.append((radius * (1 - waist * np.sin(np.pi * t)), bevel + t * (body_h - bevel)))
    for t in np.linspace(0.0, 1.0, 8)[1:]:
        s = t * t * (3 - 2 * t)  # smoothstep shoulder
        pts.append((radius + (neck_r - radius) * s, body_h + t * shoulder_h))
    top_of_neck = body_h + shoulder_h + neck_h
    pts += [(neck_r, top_of_neck), (cap_r, top_of_neck), (cap_r, height), (0, height)]
    mesh = _lathe(np.array(pts))
    if rng.random() < 0.3:  # shampoo-like flattened section, as some real bottles have
        mesh.apply_scale([1.0, 1.0, rng.uniform(0.55, 0.85)])
    return mesh, {}


def _bowl(rng, size):
    radius, height = 0.25 * (size[0] + size[2]), size[1]
    foot_r = radius * rng.uniform(0.35, 0.6)
    foot_h = max(0.002, height * rng.uniform(0.03, 0.1))
    wall = max(0.003, radius * rng.uniform(0.03, 0.06))
    power = rng.uniform(0.45, 0.9)  # < 1: rounded wall, near 1: conical
    lip = wall * rng.uniform(0.0, 0.8)
    outer = [(0, 0), (foot_r, 0), (foot_r, foot_h)]
    for t in np.linspace(0.0, 1.0, 12)[1:]:
        outer.append((foot_r + (radius - foot_r) * t**power, foot_h + (height - foot_h) * t))
    inner = []
    for t in np.linspace(1.0, 0.0, 12)[1:]:
        h = foot_h + wall + (height - foot_h - wall) * t
        inner.append(((foot_r - wall) * (1 - t) + (radius - wall - lip) * t**power, h))
    pts = outer + [(radius - wall - lip, height)] + inner + [(0, foot_h + wall)]
    return _lathe(np.array(pts)), {}


def _can(rng, size):
    radius, height = 0.25 * (size[0] + size[2]), size[1]
    rim = rng.uniform(0.002, 0.005)
    recess = rng.uniform(0.002, 0.006)
    top_r = radius * (rng.uniform(0.78, 0.9) if rng.random() < 0.5 else rng.uniform(0.96, 1.0))
    taper_h = height * rng.uniform(0.03, 0.12) if top_r < radius * 0.95 else rim
    pts = [
        (0, recess),
        (radius * 0.9, recess),
        (radius * 0.93, 0),
        (radius, rim),
        (radius, height - taper_h),
        (top_r, height - rim),
        (top_r, height),
        (top_r - rim, height),
        (top_r - rim, height - recess),
        (0, height - recess),
    ]
    return _lathe(np.array(pts)), {}


def _mug(rng, size):
    body_r, height = size[2] / 2, size[1]
    handle_reach = max(0.015, size[0] - 2 * body_r)
    wall = rng.uniform(0.003, 0.006)
    bottom = rng.uniform(0.005, 0.01)
    bottom_r = body_r * rng.uniform(0.8, 1.0)
    bulge = rng.uniform(0.0, 0.06) if rng.random() < 0.4 else 0.0
    outer, inner = [(0, 0), (bottom_r * 0.96, 0), (bottom_r, 0.003)], []
    for t in np.linspace(0.0, 1.0, 10)[1:]:
        r_out = bottom_r + (body_r - bottom_r) * t + body_r * bulge * np.sin(np.pi * t)
        outer.append((r_out, 0.003 + t * (height - 0.003)))
    for t in np.linspace(1.0, 0.0, 10)[:-1]:
        r_out = bottom_r + (body_r - bottom_r) * t + body_r * bulge * np.sin(np.pi * t)
        inner.append((r_out - wall, bottom + t * (height - bottom)))
    body = _lathe(np.array(outer + inner + [(bottom_r - wall, bottom), (0, bottom)]))
    # The handle: a torus loop in the xy plane, stretched in x for D-shaped or round handles.
    tube = rng.uniform(0.004, 0.008)
    span_y = height * rng.uniform(0.45, 0.8)
    torus = trimesh.creation.torus(
        major_radius=span_y / 2 - tube, minor_radius=tube, major_sections=40, minor_sections=12
    )
    centre_x = body_r - wall
    torus.apply_scale([(handle_reach + wall) / (span_y / 2), 1.0, rng.uniform(0.8, 1.2)])
    torus.apply_translation([centre_x, height * rng.uniform(0.45, 0.55), 0.0])
    mesh = _union([body, torus])
    # The cavity keeps the handle out of the inside of the cup.
    cavity = _lathe(
        np.array(
            [(0, bottom + 1e-4)]
            + [(r, h) for r, h in inner[::-1]]
            + [(inner[0][0], height + 0.02), (0, height + 0.02)]
        )
    )
    mesh = _difference(mesh, cavity)
    # Keep the tight box's z extent equal to the body diameter: the torus is thinner than the body.
    return mesh, {"body_axis_x": 0.0, "body_radius": max(r for r, _ in outer)}


def _laptop(rng, size):
    width = size[0]
    depth = width * rng.uniform(0.62, 0.78)
    lid = depth * rng.uniform(0.9, 1.0)
    base_t = rng.uniform(0.012, 0.022)
    lid_t = rng.uniform(0.005, 0.01)
    angle = np.deg2rad(rng.uniform(60.0, 150.0))  # between base and lid, as NOCS's laptops open
    parts = [_box([width, base_t, depth], [0, base_t / 2, 0])]
    if rng.random() < 0.7:
        parts = [_difference(parts[0], _box([width * 0.85, 0.004, depth * 0.4], [0, base_t, -depth * 0.1]))]
    # Closed, the lid would lie on the base from the hinge towards +z; opening it by `angle` turns
    # it about x at the hinge (back edge, sunk 2 mm into the base so the union is solid).
    lid_box = _box([width, lid_t, lid], [0, lid_t / 2, lid / 2])
    lid_box.apply_transform(trimesh.transformations.rotation_matrix(-angle, [1, 0, 0]))
    lid_box.apply_translation([0, base_t - 0.002, -depth / 2 + lid_t])
    mesh = _union(parts + [lid_box])
    return mesh, {"hinge_angle_deg": float(np.rad2deg(angle))}


def _camera(rng, size):
    body_w, body_h = size[0], size[1] * rng.uniform(0.7, 0.85)
    body_d = size[2] * rng.uniform(0.35, 0.55)
    parts = [_box([body_w, body_h, body_d], [0, body_h / 2, 0])]
    lens_len_total = size[2] - body_d
    lens_r = min(body_w, body_h) * rng.uniform(0.3, 0.42)
    z = body_d / 2
    for k in range(int(rng.integers(1, 4))):  # 1-3 stacked barrels, each a little narrower
        seg = lens_len_total * (rng.uniform(0.3, 0.6) if k < 2 else 1.0)
        seg = min(seg, size[2] / 2 + lens_len_total - z) if k == 2 else seg
        r = lens_r * (1.0 - 0.12 * k)
        parts.append(_cylinder_z(r, seg + 0.002, [0, body_h * 0.45, z + seg / 2 - 0.001], sections=32))
        z += seg
    grip_w = body_w * rng.uniform(0.15, 0.3)
    parts.append(
        _box(
            [grip_w, body_h * 0.9, body_d * rng.uniform(0.4, 0.7)],
            [-(body_w - grip_w) / 2, body_h * 0.45, body_d * 0.5],
        )
    )
    hump_h = size[1] - body_h
    parts.append(
        _box(
            [body_w * rng.uniform(0.25, 0.45), hump_h + 0.002, body_d * rng.uniform(0.5, 0.9)],
            [0, body_h + hump_h / 2 - 0.001, 0],
        )
    )
    parts.append(_cylinder_y(0.005, 0.006, [-body_w * 0.3, body_h + 0.002, 0], sections=16))
    return _union(parts), {}


_BUILDERS = {"bottle": _bottle, "bowl": _bowl, "camera": _camera, "can": _can, "laptop": _laptop, "mug": _mug}
# Log-normal spread of each axis around the REAL275 mean, and the shared overall scale.
_SPREAD = {
    "bottle": (0.08, 0.18),
    "bowl": (0.08, 0.15),
    "camera": (0.08, 0.12),
    "can": (0.08, 0.15),
    "laptop": (0.05, 0.1),
    "mug": (0.06, 0.1),
}


def _clean(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Centre on the tight box, round to the 1 um the OBJ files keep, merge and drop slivers."""
    mesh.apply_translation(-0.5 * (mesh.bounds[0] + mesh.bounds[1]))
    mesh = trimesh.Trimesh(np.round(mesh.vertices, 6), mesh.faces, process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    return mesh


def make_category_mesh(category: int, rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict]:
    """A fresh random instance of ``category`` (0-based), centred on its tight box and watertight.

    A draw whose boolean result is not watertight after the OBJ rounding (rare: a sliver where two
    parts meet) is redrawn from the same generator, so the result stays a function of the seed.
    """
    name = CATEGORY_NAMES[category]
    mean = mean_size_table("real")[category].astype(np.float64)
    axis_sigma, overall_sigma = _SPREAD[name]
    for _attempt in range(8):
        overall = np.exp(rng.normal(0.0, overall_sigma))
        size = np.array([_spread(rng, m * overall, axis_sigma) for m in mean])
        raw, info = _BUILDERS[name](rng, size)
        centre = 0.5 * (raw.bounds[0] + raw.bounds[1])
        mesh = _clean(raw)
        if mesh.is_watertight and mesh.volume > 0:
            break
    else:
        raise RuntimeError(f"could not build a watertight {name} in 8 draws")
    if name == "mug":
        info["body_axis_x"] = float(-centre[0])
        info["handle_x_min"] = float(-centre[0] + info["body_radius"] + 0.001)
    return mesh, info


def make_distractor_mesh(kind: str, rng: np.random.Generator) -> trimesh.Trimesh:
    scale = rng.uniform(0.04, 0.14)
    if kind == "box":
        mesh = trimesh.creation.box(extents=scale * rng.uniform(0.4, 1.0, size=3))
    elif kind == "cylinder":
        mesh = _cylinder_y(
            scale * rng.uniform(0.2, 0.5), scale * rng.uniform(0.5, 1.5), [0, 0, 0], sections=32
        )
    elif kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=scale / 2)
    elif kind == "blob":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=scale / 2)
        direction = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
        bumps = sum(
            rng.normal(0, 0.12)
            * np.sin(rng.uniform(1, 4) * direction @ rng.normal(size=3) + rng.uniform(0, 6))
            for _ in range(4)
        )
        mesh.vertices = mesh.vertices * (1.0 + bumps)[:, None] * rng.uniform(0.6, 1.2, size=3)
    else:
        raise ValueError(f"unknown distractor kind {kind!r}; known: {', '.join(DISTRACTOR_KINDS)}")
    return _clean(mesh)


def _instance_color(rng, key) -> np.ndarray:
    base = np.asarray(_PALETTE[key][int(rng.integers(len(_PALETTE[key])))])
    return np.clip(base + rng.normal(0, 0.06, size=3), 0.02, 1.0)


def build_pool(split: str, per_category: int, seed: int, distractors: int = 0) -> list[InstanceModel]:
    """The instance pool of ``split`` ("train" or "test"): ``per_category`` instances of each category.

    Each instance depends only on (seed, split, category, index), so pools are reproducible and the
    train and test pools never share an instance. Names follow REAL275: the category is the prefix
    and every name ends in ``_norm``. ``distractors`` > 0 builds a distractor pool instead.
    """
    if split not in POOL_CODES:
        raise ValueError(f"pool split must be one of {sorted(POOL_CODES)}, got {split!r}")
    pool = []
    if distractors:
        for k in range(distractors):
            rng = np.random.default_rng([seed, POOL_CODES["distractor"], k])
            kind = DISTRACTOR_KINDS[k % len(DISTRACTOR_KINDS)]
            mesh = make_distractor_mesh(kind, rng)
            pool.append(
                InstanceModel(
                    f"distractor_{kind}_{k:02d}",
                    -1,
                    np.asarray(mesh.vertices, np.float64),
                    np.asarray(mesh.faces, np.int64),
                    _instance_color(rng, "distractor"),
                )
            )
        return pool
    for category, name in enumerate(CATEGORY_NAMES):
        for k in range(per_category):
            rng = np.random.default_rng([seed, POOL_CODES[split], category, k])
            mesh, info = make_category_mesh(category, rng)
            model = InstanceModel(
                f"{name}_synth_{split}{k:02d}_norm",
                category,
                np.asarray(mesh.vertices, np.float64),
                np.asarray(mesh.faces, np.int64),
                _instance_color(rng, name),
            )
            if name == "mug":
                model.body_axis_x = info["body_axis_x"]
                model.handle_x_min = info["handle_x_min"]
            pool.append(model)
    return pool
