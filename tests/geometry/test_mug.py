import numpy as np
import pytest

from hspose.categories import MUG_ID
from hspose.geometry import mug_recentring, recentre_mug_pose
from hspose.synth.meshes import build_pool


def test_mug_recentring_puts_the_body_axis_at_the_origin():
    mug = [m for m in build_pool("test", 1, seed=0) if m.category == MUG_ID][0]
    diagonal = np.linalg.norm(mug.extents)
    shift, scale = mug_recentring(mug.vertices / diagonal)
    assert shift[0] * diagonal == pytest.approx(-mug.body_axis_x, abs=1e-5)
    assert np.linalg.norm(2 * np.abs((mug.vertices / diagonal + shift) * scale).max(0)) == pytest.approx(1.0)


def test_mug_recentring_of_a_box_body_with_a_handle_by_hand():
    # Body: x in [-0.3, 0.1], z in [-0.2, 0.2] (diameter 0.4 = z extent); handle out to x = 0.25.
    body = np.array([[x, y, z] for x in (-0.3, 0.1) for y in (-0.25, 0.25) for z in (-0.2, 0.2)])
    points = np.vstack([body, [[0.25, 0.0, 0.0]]])
    shift, scale = mug_recentring(points)
    assert shift.tolist() == pytest.approx([-0.2 + 0.3, 0.0, 0.0])  # body axis x = -0.1 → origin
    half = np.abs(points + shift).max(0)  # (0.35, 0.25, 0.2)
    assert half.tolist() == pytest.approx([0.35, 0.25, 0.2])
    assert scale == pytest.approx(1 / np.linalg.norm(2 * half))
    with pytest.raises(ValueError, match="mug points"):
        mug_recentring(np.zeros((0, 3)))


def test_recentred_pose_maps_the_recentred_model_onto_the_same_camera_points():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.4, 0.4, (50, 3))
    shift, mug_scale = mug_recentring(points)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rotation = q * np.sign(np.linalg.det(q))
    s, t = 0.17, np.array([0.05, -0.02, 0.8])
    camera = s * points @ rotation.T + t
    s2, t2 = recentre_mug_pose(s, rotation, t, shift, mug_scale)
    recentred = (points + shift) * mug_scale
    np.testing.assert_allclose(s2 * recentred @ rotation.T + t2, camera, atol=1e-12)
