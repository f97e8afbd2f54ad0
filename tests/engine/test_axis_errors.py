"""``axis_errors_deg`` and ``constant_axes`` (the learning guards' yardsticks) on hand-computed cases."""

import numpy as np
import pytest

from hspose.engine.hooks import axis_errors_deg, constant_axes


def about(axis, degrees):
    """Rotation about x, y or z by ``degrees`` (columns: the object's axes in the camera frame)."""
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


# Ground truth: identity, 90° about z (y axis → -x, x axis → +y), 90° about x (y axis → +z).
ROTATIONS = np.stack([np.eye(3), about("z", 90), about("x", 90)])
GT_T = np.array([[0.0, 0.0, 0.7], [0.1, 0.0, 0.8], [-0.1, 0.1, 0.9]])


def unit(*v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def test_median_errors_by_hand():
    # y: exact (0°); (0, 1, 0) against -x (90°); 30° off +z in the y-z plane (30°) → median 30°.
    axis_y = np.stack([unit(0, 1, 0), unit(0, 1, 0), unit(0, np.sin(np.radians(30)), np.cos(np.radians(30)))])
    # x: 10° off +x (10°); -y against +y (180°); the third sample has no defined x axis, and its
    # 180° error must not count → median of 10° and 180° = 95°.
    axis_x = np.stack([unit(np.cos(np.radians(10)), np.sin(np.radians(10)), 0), unit(0, -1, 0), unit(-1, 0, 0)])
    x_valid = np.array([True, True, False])
    # translation: 1 cm, 4 cm, 2 cm off → median 2 cm (the mean would be 2.33).
    translation = GT_T + np.array([[0.01, 0, 0], [0, 0.04, 0], [0, 0, -0.02]])
    errors = axis_errors_deg(axis_y, axis_x, translation, ROTATIONS, GT_T, x_valid)
    assert set(errors) == {"y_deg", "x_deg", "t_cm"}
    assert errors["y_deg"] == pytest.approx(30.0, abs=1e-9)
    assert errors["x_deg"] == pytest.approx(95.0, abs=1e-9)
    assert errors["t_cm"] == pytest.approx(2.0, abs=1e-9)
    # with every x axis defined, the third sample's 180° counts: median of 10°, 180°, 180° = 180°
    errors = axis_errors_deg(axis_y, axis_x, translation, ROTATIONS, GT_T, np.ones(3, bool))
    assert errors["x_deg"] == pytest.approx(180.0, abs=1e-9)


def test_exact_axes_give_zero_and_rounding_above_one_is_clipped():
    axis_y = ROTATIONS[:, :, 1] * (1 + 1e-12)  # a cosine a rounding step above 1: 0°, not nan
    errors = axis_errors_deg(axis_y, ROTATIONS[:, :, 0], GT_T, ROTATIONS, GT_T, np.ones(3, bool))
    assert errors == {"y_deg": 0.0, "x_deg": 0.0, "t_cm": 0.0}


def test_no_defined_x_axis_gives_nan():
    errors = axis_errors_deg(ROTATIONS[:, :, 1], ROTATIONS[:, :, 0], GT_T, ROTATIONS, GT_T, np.zeros(3, bool))
    assert np.isnan(errors["x_deg"]) and errors["y_deg"] == 0.0


def test_constant_axes_by_hand():
    rotations = ROTATIONS[:2]  # y axes +y and -x, x axes +x and +y
    y, x = constant_axes(rotations, np.array([True, True]))
    np.testing.assert_allclose(y, unit(-1, 1, 0), atol=1e-15)
    np.testing.assert_allclose(x, unit(1, 1, 0), atol=1e-15)
    # only the x-valid samples' x axes are averaged; every sample's y axis is
    y, x = constant_axes(rotations, np.array([False, True]))
    np.testing.assert_allclose(y, unit(-1, 1, 0), atol=1e-15)
    np.testing.assert_allclose(x, [0.0, 1.0, 0.0], atol=1e-15)
    # no x-valid sample: the x axis defaults to +x
    y, x = constant_axes(ROTATIONS, np.zeros(3, bool))
    np.testing.assert_allclose(y, unit(-1, 1, 1), atol=1e-15)
    np.testing.assert_allclose(x, [1.0, 0.0, 0.0], atol=0)


def test_the_constant_predictor_scores_its_own_mean_direction():
    """The yardstick as the learning curve uses it: the constant axes' errors, by hand."""
    y, x = constant_axes(ROTATIONS[:2], np.array([True, True]))
    n = 2
    errors = axis_errors_deg(np.tile(y, (n, 1)), np.tile(x, (n, 1)), GT_T[:2], ROTATIONS[:2], GT_T[:2],
                             np.ones(n, bool))
    # the mean of two perpendicular unit vectors is 45° from each
    assert errors["y_deg"] == pytest.approx(45.0, abs=1e-9) and errors["x_deg"] == pytest.approx(45.0, abs=1e-9)
