"""Procedural instances: watertight, in the NOCS object frame, sizes around the REAL275 means."""

import numpy as np
import pytest
import trimesh

from hspose.categories import CATEGORY_NAMES, mean_size_table
from hspose.synth.meshes import DISTRACTOR_KINDS, build_pool, make_category_mesh, make_distractor_mesh


@pytest.mark.parametrize("category", range(6))
def test_category_meshes_are_watertight_centred_and_sized(category):
    sizes = []
    for k in range(5):
        mesh, _ = make_category_mesh(category, np.random.default_rng([5, category, k]))
        assert mesh.is_watertight, (CATEGORY_NAMES[category], k)
        assert mesh.volume > 0
        np.testing.assert_allclose(
            mesh.bounds[0] + mesh.bounds[1], 0.0, atol=1e-6
        )  # tight-box centre, to 1 um
        sizes.append(mesh.extents)
    ratio = np.mean(sizes, axis=0) / mean_size_table("real")[category]
    assert np.all((ratio > 0.5) & (ratio < 1.6)), (CATEGORY_NAMES[category], ratio)
    # Intra-category variety: instances differ.
    assert np.std(np.asarray(sizes), axis=0).max() > 0.003


def test_lathe_categories_are_round_about_y():
    for name in ("bottle", "bowl", "can"):
        mesh, _ = make_category_mesh(CATEGORY_NAMES.index(name), np.random.default_rng(1))
        radial = np.linalg.norm(mesh.vertices[:, [0, 2]], axis=1)
        assert radial.max() == pytest.approx(mesh.extents[0] / 2, rel=0.02)


def test_mug_handle_points_to_plus_x():
    for k in range(4):
        mesh, info = make_category_mesh(CATEGORY_NAMES.index("mug"), np.random.default_rng([2, k]))
        # The body is a lathe about x = body_axis_x; only the handle reaches beyond its radius.
        beyond = mesh.vertices[:, 0] > info["handle_x_min"]
        assert beyond.sum() > 20
        assert not np.any(mesh.vertices[:, 0] < info["body_axis_x"] - info["body_radius"] - 1e-6)
        assert mesh.extents[2] == pytest.approx(2 * info["body_radius"], rel=1e-3)


def test_camera_lens_towards_plus_z_and_laptop_hinge_along_x():
    cam, _ = make_category_mesh(CATEGORY_NAMES.index("camera"), np.random.default_rng(4))
    front = cam.vertices[cam.vertices[:, 2] > cam.bounds[1, 2] - 1e-4]
    # The lens front is a round cap far narrower than the body.
    assert np.ptp(front[:, 0]) < 0.8 * cam.extents[0]
    for k in range(6):
        laptop, info = make_category_mesh(CATEGORY_NAMES.index("laptop"), np.random.default_rng([6, k]))
        assert 60 <= info["hinge_angle_deg"] <= 150
        top = laptop.vertices[laptop.vertices[:, 1] > laptop.bounds[1, 1] - 1e-4]
        # The lid's top edge is a line along x, at the back (-z) half for angles >= 90.
        assert np.ptp(top[:, 0]) == pytest.approx(laptop.extents[0], rel=1e-6)
        if info["hinge_angle_deg"] >= 90:
            assert top[:, 2].mean() < 0


@pytest.mark.parametrize("kind", DISTRACTOR_KINDS)
def test_distractors_are_watertight(kind):
    mesh = make_distractor_mesh(kind, np.random.default_rng(0))
    assert mesh.is_watertight


def test_pools_are_reproducible_and_disjoint():
    a, b = build_pool("train", 1, seed=3), build_pool("train", 1, seed=3)
    test = build_pool("test", 1, seed=3)
    assert [m.name for m in a] == [m.name for m in b]
    assert all(np.array_equal(x.vertices, y.vertices) for x, y in zip(a, b))
    assert not {m.name for m in a} & {m.name for m in test}
    assert all(not np.array_equal(x.extents, y.extents) for x, y in zip(a, test))
    assert all(m.name.startswith(CATEGORY_NAMES[m.category]) and m.name.endswith("_norm") for m in a)
    assert all(trimesh.Trimesh(m.vertices, m.faces).is_watertight for m in a)
    with pytest.raises(ValueError, match="pool split"):
        build_pool("val", 1, seed=0)
