"""Ray casting against analytic depth, and embreex against the numpy z-buffer oracle."""

import numpy as np
import pytest
import trimesh

from hspose.synth.render import (
    PosedMesh,
    _convex_fan,
    clip_polygon_near,
    pixel_directions,
    render,
    table_triangles,
)

FX, FY, CX, CY, W, H = 150.0, 148.0, 80.3, 59.7, 160, 120


def _plane(normal, offset, half=3.0):
    """Two triangles of the plane n.x = offset (large square around its foot point)."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    foot = normal * offset
    a = np.cross(normal, [0, 1, 0] if abs(normal[1]) < 0.9 else [1, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    quad = np.array([foot + half * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    return table_triangles(quad)


@pytest.mark.parametrize("backend", ["embree", "numpy"])
def test_tilted_plane_depth_is_analytic(backend):
    normal, offset = np.array([0.2, -0.3, -1.0]), -1.2
    out = render([_plane(normal, offset)], FX, FY, CX, CY, W, H, backend)
    v, u = np.mgrid[0:H, 0:W]
    d = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u, float)], -1)  # integer pixel centres
    n = normal / np.linalg.norm(normal)
    expected = offset / (d @ n)
    assert np.all(out.index == 0)
    np.testing.assert_allclose(out.depth, expected, atol=2e-6, rtol=0)


@pytest.mark.parametrize("backend", ["embree", "numpy"])
def test_box_front_face_depth_and_silhouette(backend):
    box = trimesh.creation.box(extents=[0.2, 0.1, 0.3])
    box.apply_translation([0.05, -0.02, 0.9])
    out = render([box.triangles.astype(np.float32)], FX, FY, CX, CY, W, H, backend)
    v, u = np.mgrid[0:H, 0:W]
    x, y = (u - CX) / FX * 0.75, (v - CY) / FY * 0.75  # the front face is the plane z = 0.75
    inside = (np.abs(x - 0.05) < 0.1 - 1e-6) & (np.abs(y + 0.02) < 0.05 - 1e-6)
    outside = (np.abs(x - 0.05) > 0.1 + 1e-3) | (np.abs(y + 0.02) > 0.05 + 1e-3)
    np.testing.assert_allclose(out.depth[inside], 0.75, atol=1e-6)
    assert np.all(out.index[inside] == 0)
    # Rays outside the front face may still graze the sides, but never closer than 0.75.
    assert np.all((out.depth[outside] == 0) | (out.depth[outside] > 0.75 - 1e-6))
    assert inside.sum() > 100


def test_embree_agrees_with_numpy_zbuffer_on_occluding_meshes():
    rng = np.random.default_rng(3)
    meshes = []
    for _k in range(4):
        m = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.05, 0.12))
        m.vertices *= rng.uniform(0.6, 1.4, size=3)
        m.apply_translation([rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), rng.uniform(0.6, 0.9)])
        meshes.append(m.triangles.astype(np.float32))
    meshes.append(_plane([0, 0.5, -1], -1.1))
    a = render(meshes, FX, FY, CX, CY, W, H, "embree")
    b = render(meshes, FX, FY, CX, CY, W, H, "numpy")
    same = a.index == b.index
    assert same.mean() > 0.999  # only pixels exactly on a shared edge may differ
    both = same & (a.index >= 0)
    assert np.abs(a.depth[both] - b.depth[both]).max() < 1e-5
    assert len(np.unique(a.index)) >= 4  # the plane and at least three of the spheres are seen
    cos = np.abs(np.einsum("hwi,hwi->hw", a.normal, b.normal)) / (
        np.linalg.norm(a.normal, axis=-1) * np.linalg.norm(b.normal, axis=-1) + 1e-12
    )
    assert np.all(cos[both] > 0.999)


def test_near_plane_clipping_keeps_the_front_part():
    quad = np.array([[-1, 0.5, -1.0], [1, 0.5, -1.0], [1, 0.5, 2.0], [-1, 0.5, 2.0]])
    clipped = clip_polygon_near(quad, 0.02)
    assert clipped[:, 2].min() == pytest.approx(0.02)
    assert len(table_triangles(quad)) == 2
    assert len(table_triangles(quad - [0, 0, 5])) == 0


def test_pixel_directions_use_integer_centres():
    d = pixel_directions(FX, FY, CX, CY, W, H).reshape(H, W, 3)
    assert d[0, 0, 0] == pytest.approx(-CX / FX)
    assert d[5, 7, 1] == pytest.approx((5 - CY) / FY)
    assert np.all(d[..., 2] == 1)


def test_bad_backend_is_rejected():
    with pytest.raises(ValueError, match="backend"):
        render([], FX, FY, CX, CY, W, H, "opengl")


def _rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


@pytest.mark.parametrize("backend", ["embree", "numpy"])
def test_posed_meshes_render_like_their_camera_frame_triangles(backend):
    rng = np.random.default_rng(5)
    posed, flat = [], []
    for k in range(3):
        m = trimesh.creation.icosphere(subdivisions=2, radius=0.08)
        m.vertices *= [1.3, 0.8, 1.0]
        tris = m.triangles.astype(np.float32)
        rot, t = _rotation(rng), np.array([0.12 * (k - 1), 0.03 * k, 0.8 + 0.1 * k])
        posed.append(PosedMesh(tris, rot, t, key=("sphere", k)))
        flat.append(posed[-1].camera_triangles())
    table = _plane([0, 0.4, -1], -1.2)
    a = render(posed + [table], FX, FY, CX, CY, W, H, backend)
    b = render(flat + [table], FX, FY, CX, CY, W, H, backend)
    same = a.index == b.index
    assert same.mean() > 0.999
    both = same & (a.index >= 0)
    assert np.abs(a.depth[both] - b.depth[both]).max() < 1e-5
    assert set(np.unique(a.index)) == {0, 1, 2, 3}
    length = np.linalg.norm(a.normal[a.index >= 0], axis=-1)
    np.testing.assert_allclose(length, 1.0, atol=1e-5)  # unit normals on hits


def test_scene_cache_follows_the_triangles_not_only_the_key():
    big = trimesh.creation.box(extents=[0.3, 0.3, 0.3]).triangles.astype(np.float32)
    small = trimesh.creation.box(extents=[0.1, 0.1, 0.1]).triangles.astype(np.float32)
    where = (np.eye(3), np.array([0.0, 0.0, 1.0]))
    a = render([PosedMesh(big, *where, key="box")], FX, FY, CX, CY, W, H)
    b = render([PosedMesh(small, *where, key="box")], FX, FY, CX, CY, W, H)  # same key, other mesh
    c = render([small + np.float32([0, 0, 1])], FX, FY, CX, CY, W, H)
    assert (a.index == 0).sum() > (b.index == 0).sum() > 0
    assert np.array_equal(b.index, c.index)


def test_meshes_off_screen_behind_or_through_the_camera():
    box = trimesh.creation.box(extents=[0.2, 0.2, 0.2]).triangles.astype(np.float32)
    left = box + np.float32([-5.0, 0.0, 1.0])  # in front, but projects far left of the image
    behind = box + np.float32([0.0, 0.0, -1.0])
    out = render([left, behind], FX, FY, CX, CY, W, H)
    assert np.all(out.index == -1) and np.all(out.depth == 0)
    # A mesh crossing the camera plane: every ray is cast; the part in front is seen.
    through = box * np.float32([10, 10, 10]) + np.float32([0.0, 0.0, 0.5])
    a = render([through], FX, FY, CX, CY, W, H)
    np.testing.assert_allclose(a.depth[a.index == 0], 1.5, atol=1e-5)  # the far face z = 0.5 + 1
    assert np.all(a.index == 0)


def test_convex_fans_are_intersected_analytically_only_when_planar_and_convex():
    quad = np.array([[-1, 0.5, 1.0], [1, 0.5, 1.0], [1, 0.5, 3.0], [-1, 0.5, 3.0]])
    assert _convex_fan(table_triangles(quad)) is not None
    bent = table_triangles(quad).copy()
    bent[1, 2, 1] += 0.01  # the far corner leaves the plane
    assert _convex_fan(bent) is None
    box = trimesh.creation.box(extents=[0.2, 0.2, 0.2]).triangles.astype(np.float32) + np.float32([0, 0, 1])
    assert _convex_fan(box) is None
    # A non-convex fan (an arrow head) goes through embree, and still matches the oracle.
    arrow = np.array([[0, 0, 1.0], [0.3, 0.3, 1.0], [0.0, -0.1, 1.0], [-0.3, 0.3, 1.0]])
    fan = np.stack([arrow[[0, 1, 2]], arrow[[0, 2, 3]]]).astype(np.float32)
    assert _convex_fan(fan) is None
    a = render([fan], FX, FY, CX, CY, W, H, "embree")
    b = render([fan], FX, FY, CX, CY, W, H, "numpy")
    assert (a.index == b.index).mean() > 0.998 and (a.index == 0).sum() > 100
