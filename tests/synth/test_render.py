"""Ray casting against analytic depth, and embreex against the numpy z-buffer oracle."""

import numpy as np
import pytest
import trimesh

from hspose.synth.render import clip_polygon_near, pixel_directions, render, table_triangles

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
