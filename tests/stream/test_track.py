"""PoseTracker: association by category and box IoU; smoothing lowers the jitter of a known trajectory."""

import numpy as np
import pytest
import torch

from hspose.geometry.image_boxes import box_iou_2d
from hspose.geometry.rotation import rotation_angle_deg
from hspose.stream.track import PoseTracker, chordal_mean


def angles_deg(a, b) -> np.ndarray:
    """Geodesic angles between two (lists of) float64 rotation matrices."""
    return rotation_angle_deg(torch.tensor(np.asarray(a)), torch.tensor(np.asarray(b))).numpy()


def rotation_about(axis, angle):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def test_box_iou_against_hand_computed_values():
    assert box_iou_2d(np.array([0, 0, 10, 10]), np.array([0, 0, 10, 10])) == 1.0
    assert box_iou_2d(np.array([0, 0, 10, 10]), np.array([0, 5, 10, 15])) == pytest.approx(50 / 150)
    assert box_iou_2d(np.array([0, 0, 10, 10]), np.array([20, 20, 30, 30])) == 0.0


def test_chordal_mean_of_two_rotations_lies_on_their_geodesic():
    a, b = rotation_about([1, 2, 3], 0.3), rotation_about([1, 2, 3], 0.3) @ rotation_about([0, 1, 0], 0.8)
    mean = chordal_mean(np.stack([a, b]), np.array([0.5, 0.5]))
    np.testing.assert_allclose(mean @ mean.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(mean) == pytest.approx(1.0)
    # equal weights: the midpoint of the geodesic, 0.4 rad from each end
    assert angles_deg(a, mean) == pytest.approx(np.degrees(0.4), abs=1e-9)
    assert angles_deg(b, mean) == pytest.approx(np.degrees(0.4), abs=1e-9)
    np.testing.assert_allclose(mean, a @ rotation_about([0, 1, 0], 0.4), atol=1e-12)


def trajectory(frames=80):
    """True pose per frame: turning 0.5°/frame about a tilted axis, moving 1 mm/frame (15°/s, 3 cm/s at 30 Hz)."""
    rotations = [rotation_about([0.3, 1, 0.2], np.radians(0.5 * i)) for i in range(frames)]
    translations = [np.array([-0.1 + 0.001 * i, 0.05, 0.8]) for i in range(frames)]
    return rotations, translations


def noisy(rotations, translations, rng, sigma_t=0.005, sigma_deg=3.0):
    out_r = [r @ rotation_about(rng.normal(size=3), np.radians(sigma_deg) * rng.normal()) for r in rotations]
    out_t = [t + rng.normal(scale=sigma_t, size=3) for t in translations]
    return out_r, out_t


def test_smoothing_lowers_the_pose_jitter_of_a_known_trajectory():
    rng = np.random.default_rng(0)
    true_r, true_t = trajectory()
    obs_r, obs_t = noisy(true_r, true_t, rng)
    tracker = PoseTracker(alpha=0.4)
    smooth_r, smooth_t, ids = [], [], []
    size = np.array([0.1, 0.1, 0.1])
    for r, t in zip(obs_r, obs_t):
        u = int(round(600 * t[0] / t[2] + 320))
        (track,) = tracker.update([5], [np.array([200, u - 40, 280, u + 40])], [r], [t], [size])
        smooth_r.append(track.rotation)
        smooth_t.append(track.translation)
        ids.append(track.track_id)
    assert set(ids) == {0}  # one object, one track throughout
    warm = slice(5, None)

    def errors(rs, ts):
        rot = angles_deg(rs, true_r)[warm]
        trans = np.linalg.norm(np.array(ts) - np.array(true_t), axis=1)[warm]
        return rot.mean(), np.sqrt((trans ** 2).mean())

    def jitter(ts):
        # frame-to-frame motion beyond the true motion
        steps = np.diff(np.array(ts), axis=0) - np.diff(np.array(true_t), axis=0)
        return np.sqrt((np.linalg.norm(steps, axis=1)[warm] ** 2).mean())

    raw_rot, raw_trans = errors(obs_r, obs_t)
    smooth_rot, smooth_trans = errors(smooth_r, smooth_t)
    # measured with this seed (alpha 0.4): error to the truth, rotation 2.9° → 1.8°, translation
    # 8.7 → 4.6 mm; frame-to-frame jitter, translation 12.6 → 3.9 mm, rotation step 4.5° → 1.5°
    assert smooth_rot < 0.75 * raw_rot
    assert smooth_trans < 0.75 * raw_trans
    assert jitter(smooth_t) < 0.5 * jitter(obs_t)
    raw_steps = angles_deg(obs_r[:-1], obs_r[1:])
    smooth_steps = angles_deg(smooth_r[:-1], smooth_r[1:])
    assert np.mean(smooth_steps[5:]) < 0.5 * np.mean(raw_steps[5:])


def test_association_by_category_and_box_and_track_expiry():
    tracker = PoseTracker(alpha=0.5, max_missed=1)
    eye, t, s = np.eye(3), np.array([0, 0, 0.8]), np.ones(3) * 0.1
    left, right = np.array([100, 100, 200, 200]), np.array([100, 300, 200, 400])
    a, b = tracker.update([5, 5], [left, right], [eye, eye], [t, t + 0.05], [s, s])
    assert (a.track_id, b.track_id) == (0, 1)
    # swapped order, same boxes: each observation keeps its own track
    b2, a2 = tracker.update([5, 5], [right + 5, left + 5], [eye, eye], [t + 0.05, t], [s, s])
    assert (a2.track_id, b2.track_id) == (0, 1)
    # same box, other category: a new track
    (c,) = tracker.update([1], [left], [eye], [t], [s])
    assert c.track_id == 2
    tracker.update([1], [left], [eye], [t], [s])  # tracks 0 and 1 now missed twice > max_missed
    assert sorted(tr.track_id for tr in tracker.tracks) == [2]
    # a jump beyond reset_distance restarts the filter at the observation
    (c2,) = tracker.update([1], [left], [eye], [t + 0.5], [s])
    np.testing.assert_allclose(c2.translation, t + 0.5)
    # a turn beyond reset_angle (45°) restarts it too; a smaller one is smoothed
    turned = rotation_about([0, 0, 1], np.radians(60))
    (c3,) = tracker.update([1], [left], [turned], [t + 0.5], [s])
    np.testing.assert_allclose(c3.rotation, turned, atol=1e-12)
    (c4,) = tracker.update([1], [left], [turned @ rotation_about([0, 0, 1], np.radians(30))], [t + 0.5], [s])
    assert angles_deg(turned, c4.rotation) == pytest.approx(0.5 * 30, abs=1e-6)  # alpha 0.5: half way
    with pytest.raises(ValueError, match=r"alpha must be in \(0, 1\]"):
        PoseTracker(alpha=0)
