"""Projection and box overlays."""

import numpy as np
import pytest

from hspose.evaluation.visualize import box_corners, box_edges, draw_pose_boxes, project_points

K = np.array([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]])


def test_project_points_hand_calculation():
    uv = project_points(np.array([[0.1, -0.05, 0.5], [0.0, 0.0, 2.0]]), K)
    # u = 591.0125·0.1/0.5 + 322.525 = 440.7275; v = 590.16775·(−0.05)/0.5 + 244.11084 = 185.094065
    assert uv[0] == pytest.approx([440.7275, 185.094065])
    assert uv[1] == pytest.approx([322.525, 244.11084])
    with pytest.raises(ValueError, match=r"points \(N, 3\)"):
        project_points(np.zeros((3, 2)), K)


def test_box_corners_order_and_edges():
    c = box_corners(np.array([2.0, 4.0, 6.0]))
    assert c.shape == (8, 3)
    assert c[0].tolist() == [1, 2, 3] and c[1].tolist() == [1, 2, -3] and c[2].tolist() == [-1, 2, 3]
    assert c[4].tolist() == [1, -2, 3] and c[7].tolist() == [-1, -2, -3]
    edges = box_edges()
    assert len(edges) == 12
    lengths = sorted(np.linalg.norm(c[i] - c[j]) for i, j in edges)
    assert lengths == [2.0] * 4 + [4.0] * 4 + [6.0] * 4


def test_draw_pose_boxes_draws_where_the_box_projects():
    image = np.zeros((480, 640, 3), np.uint8)
    size = np.array([[0.1, 0.1, 0.1]])
    out = draw_pose_boxes(
        image,
        K,
        np.eye(3)[None],
        np.array([[0.0, 0.0, 0.6]]),
        size,
        color=(255, 255, 255),
        thickness=1,
        draw_axes=False,
    )
    assert out.dtype == np.uint8 and out.shape == image.shape and image.sum() == 0  # input untouched
    # Front face corners at z = 0.55: u = ±591.0125·0.05/0.55 + 322.525.
    u_right = int(round(591.0125 * 0.05 / 0.55 + 322.525))
    v_mid = int(round(244.11084))
    assert out[v_mid - 2 : v_mid + 3, u_right - 1 : u_right + 2].max() == 255
    assert out[v_mid, 322].max() == 0  # the box centre stays empty (only edges are drawn)
    drawn = out.any(axis=2)
    cols = np.flatnonzero(drawn.any(axis=0))
    assert cols.min() >= int(322.525 - 591.0125 * 0.05 / 0.55) - 1 and cols.max() <= u_right + 1
    with_axes = draw_pose_boxes(image, K, np.eye(3)[None], np.array([[0.0, 0.0, 0.6]]), size)
    assert (with_axes[v_mid, 323:350] == [255, 0, 0]).all(axis=1).any()  # x axis in red
    behind = draw_pose_boxes(image, K, np.eye(3)[None], np.array([[0.0, 0.0, -1.0]]), size)
    assert behind.sum() == 0
