import numpy as np
import pytest

from hspose.data.preprocess import (
    Crop,
    NotEnoughPoints,
    crop_indices,
    frame_object_points,
    mask_border_noise,
    object_points,
    sample_points,
    square_window,
    window_crop,
)
from hspose.geometry.camera import REAL275


def reference_get_bbox(bbox, h=480, w=640):
    y1, x1, y2, x2 = bbox
    size = min((max(y2 - y1, x2 - x1) // 40 + 1) * 40, 440)
    cr, cc = (y1 + y2) // 2, (x1 + x2) // 2
    rmin, rmax, cmin, cmax = cr - size // 2, cr + size // 2, cc - size // 2, cc + size // 2
    if rmin < 0:
        rmax += -rmin
        rmin = 0
    if cmin < 0:
        cmax += -cmin
        cmin = 0
    if rmax > h:
        rmin -= rmax - h
        rmax = h
    if cmax > w:
        cmin -= cmax - w
        cmax = w
    return rmin, rmax, cmin, cmax


def test_square_window_matches_reference():
    rng = np.random.default_rng(0)
    for _ in range(300):
        y1, x1 = rng.integers(0, 470), rng.integers(0, 630)
        box = (y1, x1, min(480, y1 + rng.integers(1, 480)), min(640, x1 + rng.integers(1, 640)))
        window = square_window(box)
        assert window == reference_get_bbox(box)
        assert window[1] - window[0] == window[3] - window[2] <= 440


def test_crop_indices_against_slow_inverse_warp():
    crop = Crop(100.5, 60.0, 173.0)
    rows, cols = crop_indices(crop, 480, 640, 256)
    for i in range(0, 256, 17):
        # A crop pixel's source is the inverse affine map, nearest pixel, or outside (−1).
        src_y = (i - 128) * 173.0 / 256 + 60.0
        expected = int(np.floor(src_y + 0.5))
        assert rows[i] == (expected if 0 <= expected < 480 else -1)
        src_x = (i - 128) * 173.0 / 256 + 100.5
        assert cols[i] == int(np.floor(src_x + 0.5))


def test_ten_points_tile_to_1028_exactly():
    points = np.arange(30, dtype=np.float32).reshape(10, 3)
    out = sample_points(points, 1028, np.random.default_rng(0))
    assert out.shape == (1028, 3)
    assert np.array_equal(out[:1020], np.tile(points, (102, 1))) and np.array_equal(out[1020:], points[:8])


def test_subset_without_replacement_and_seeded():
    points = np.arange(3000 * 3, dtype=np.float32).reshape(3000, 3)
    a = sample_points(points, 1028, np.random.default_rng(5))
    b = sample_points(points, 1028, np.random.default_rng(5))
    assert np.array_equal(a, b) and len(np.unique(a[:, 0])) == 1028


def _scene():
    depth = np.zeros((480, 640), dtype=np.uint16)
    masks = np.zeros((3, 480, 640), dtype=bool)
    depth[100:200, 100:200] = 800
    masks[0, 100:200, 100:200] = True
    masks[1, 300:305, 300:305] = True  # no depth at all
    masks[2, 100:105, 150:152] = True  # 10 pixels with depth
    return depth, masks


def test_object_points_units_and_minimum():
    depth, masks = _scene()
    pts = object_points(
        depth, masks[0], REAL275, square_window((100, 100, 200, 200)), rng=np.random.default_rng(0)
    )
    assert pts.dtype == np.float32 and pts.shape == (1028, 3)
    assert np.allclose(pts[:, 2], 0.8)
    u = pts[:, 0] * REAL275.fx / 0.8 + REAL275.cx
    assert u.min() >= 99.5 and u.max() <= 199.5  # original-image u, not crop u
    with pytest.raises(NotEnoughPoints):
        # A 440-px window is subsampled to 256²: the 10 pixels give at most 10 points.
        object_points(
            depth,
            masks[2],
            REAL275,
            square_window((0, 0, 430, 430)),
            rng=np.random.default_rng(0),
            min_points=50,
        )


def test_frame_object_points_reports_skips_never_crashes():
    depth, masks = _scene()
    pts, kept, skipped = frame_object_points(depth, REAL275, masks, None, 1028, np.random.default_rng(1))
    assert pts.shape == (2, 1028, 3) and kept.tolist() == [0, 2]
    assert skipped[0][0] == 1 and "depth" in skipped[0][1]
    assert np.isfinite(pts).all()
    again = frame_object_points(depth, REAL275, masks, None, 1028, np.random.default_rng(1))[0]
    assert np.array_equal(pts, again)


def test_nan_and_negative_depth_are_invalid():
    depth, masks = _scene()
    depth_f = depth.astype(np.float32)
    depth_f[100:150] = np.nan
    depth_f[150:160] = -5
    pts, kept, _ = frame_object_points(depth_f, REAL275, masks[:1], None, 1028, np.random.default_rng(0))
    assert np.isfinite(pts).all() and (pts[..., 2] > 0).all()


def test_bad_shapes_and_dtypes():
    depth, masks = _scene()
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="masks must be"):
        frame_object_points(depth, REAL275, masks[0], None, 1028, rng)
    with pytest.raises(ValueError, match="bool"):
        frame_object_points(depth, REAL275, masks.astype(np.uint8), None, 1028, rng)
    with pytest.raises(ValueError, match="depth must be"):
        frame_object_points(depth[None], REAL275, masks, None, 1028, rng)
    with pytest.raises(ValueError, match="bboxes"):
        frame_object_points(depth, REAL275, masks, np.zeros((2, 4)), 1028, rng)


def test_mask_noise_changes_only_the_border_band():
    mask = np.zeros((40, 40), dtype=bool)
    mask[10:30, 10:30] = True
    out = mask_border_noise(mask, np.random.default_rng(0), p=1.0)
    changed = out != mask
    assert changed.any()
    assert not changed[12:29, 12:29].any() and not changed[:8].any()  # interior and far background kept
    assert np.array_equal(mask_border_noise(mask, np.random.default_rng(0), p=0.0), mask)


def test_window_crop_is_the_window():
    assert window_crop((10, 90, 20, 100)) == Crop(60.0, 50.0, 80.0)


def test_outlier_mixing_counts_and_membership():
    import numpy as np

    from hspose.data.preprocess import mix_outliers

    rng = np.random.default_rng(0)
    inside = rng.normal(size=(500, 3)).astype(np.float32)
    background = rng.normal(size=(300, 3)).astype(np.float32) + 10.0
    cloud = mix_outliers(inside, background, 0.3, 1028, rng)
    assert cloud.shape == (1028, 3)
    assert int((cloud[:, 0] > 5).sum()) == round(0.3 * 1028)
    # no background at all: the cloud stays clean rather than failing
    clean = mix_outliers(inside, background[:0], 0.3, 1028, rng)
    assert (clean[:, 0] < 5).all()
    import pytest

    with pytest.raises(ValueError, match="outlier ratio"):
        mix_outliers(inside, background, 1.0, 1028, rng)
