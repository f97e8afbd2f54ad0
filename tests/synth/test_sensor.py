"""The depth-sensor model on synthetic depth maps."""

import numpy as np

from hspose.synth.render import pixel_directions
from hspose.synth.sensor import SensorOptions, apply_sensor

FX, H, W = 300.0, 60, 80
DIRS = pixel_directions(FX, FX, W / 2, H / 2, W, H)


def _scene():
    depth = np.full((H, W), 1.0)
    depth[20:40, 20:50] = 0.6  # a box in front of a wall
    depth[:, 70:] = 0.0  # no return on the right
    normal = np.zeros((H, W, 3), np.float32)
    normal[..., 2] = -1.0
    return depth, normal


def test_everything_off_only_rounds_to_millimetres():
    depth, normal = _scene()
    depth = depth + np.random.default_rng(0).uniform(0, 0.01, depth.shape) * (depth > 0)
    mm = apply_sensor(depth, normal, DIRS, FX, SensorOptions.off(), np.random.default_rng(0))
    assert mm.dtype == np.uint16
    assert np.all(np.abs(mm.astype(float) - depth * 1000) <= 0.5 + 1e-3)
    assert np.all((mm == 0) == (depth == 0))


def test_edge_artifacts_stay_on_edges_and_are_deterministic():
    depth, normal = _scene()
    only_edges = SensorOptions(False, False, False, True, False)
    a = apply_sensor(depth, normal, DIRS, FX, only_edges, np.random.default_rng(1))
    b = apply_sensor(depth, normal, DIRS, FX, only_edges, np.random.default_rng(1))
    assert np.array_equal(a, b)
    clean = np.round(depth * 1000)
    changed = a != clean
    assert changed.any()
    rows, cols = np.nonzero(changed)
    near_edge = (np.isin(rows, [19, 20, 39, 40]) & (cols >= 19) & (cols <= 50)) | np.isin(cols, [19, 20, 49, 50, 69])
    assert np.all(near_edge)
    flying = changed & (a > 0)
    assert np.all((a[flying] > 600) & (a[flying] < 1000))  # pulled towards the far side


def test_grazing_surfaces_lose_depth_and_facing_ones_keep_it():
    depth, normal = _scene()
    grazing = normal.copy()
    grazing[..., :] = [1.0, 0.0, -0.05]  # almost along the rays
    only_grazing = SensorOptions(False, False, True, False, False)
    kept = apply_sensor(depth, normal, DIRS, FX, only_grazing, np.random.default_rng(2))
    lost = apply_sensor(depth, grazing, DIRS, FX, only_grazing, np.random.default_rng(2))
    assert np.array_equal(kept > 0, depth > 0)
    assert 0.5 < 1 - (lost > 0).sum() / (depth > 0).sum() < 0.95


def test_axial_noise_grows_with_distance():
    depth = np.concatenate([np.full((H // 2, W), 0.5), np.full((H // 2, W), 1.5)])
    normal = np.zeros((H, W, 3), np.float32)
    normal[..., 2] = -1.0
    only_noise = SensorOptions(True, False, False, False, False)
    mm = apply_sensor(depth, normal, DIRS, FX, only_noise, np.random.default_rng(3)).astype(float)
    near, far = mm[: H // 2] - 500, mm[H // 2 :] - 1500
    assert 0.8 < near.std() < 2.0 and 2.5 < far.std() < 4.5
