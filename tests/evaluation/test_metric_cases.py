"""Hand-built cases, properties and bad input for compute_nocs_map and its parts."""

import copy

import numpy as np
import pytest
from nocs_cases import config_kwargs, load_case
from scipy.spatial.transform import Rotation

from hspose.evaluation import average_precision, box_iou, compute_nocs_map, nocs_iou, pose_errors
from hspose.evaluation.boxes import box_corners

SIZES = {1: (0.087, 0.22, 0.089), 3: (0.088, 0.128, 0.156), 5: (0.346, 0.2, 0.335), 6: (0.146, 0.083, 0.114)}


def rt(rotation=None, translation=(0.0, 0.0, 0.7), scale=1.0):
    m = np.eye(4)
    m[:3, :3] = scale * (np.eye(3) if rotation is None else rotation)
    m[:3, 3] = translation
    return m


def ry(deg):
    return Rotation.from_euler("y", deg, degrees=True).as_matrix()


def frame(gt, preds):
    """gt: [(class, RT, scales, handle_vis)], preds: [(class, RT, scales, score)]."""

    def col(rows, i, shape):
        return np.array([r[i] for r in rows], dtype=float).reshape(shape)

    return {
        "gt_class_ids": np.array([g[0] for g in gt], dtype=int),
        "gt_RTs": col(gt, 1, (-1, 4, 4)),
        "gt_scales": col(gt, 2, (-1, 3)),
        "gt_handle_visibility": np.array([g[3] for g in gt], dtype=int),
        "pred_class_ids": np.array([p[0] for p in preds], dtype=int),
        "pred_RTs": col(preds, 1, (-1, 4, 4)),
        "pred_scales": col(preds, 2, (-1, 3)),
        "pred_scores": np.array([p[3] for p in preds], dtype=float),
    }


def slow_legacy_iou(rt1, s1, rt2, s2):
    """The reference's per-corner-interval "IoU" written as a plain loop over the 8 corners."""
    inter, len1, len2 = 1.0, 1.0, 1.0
    negative = False
    for sign in box_corners(np.ones(3)) * 2:
        c1 = rt1[:3, :3] @ (sign * s1 / 2) + rt1[:3, 3]
        c2 = rt2[:3, :3] @ (sign * s2 / 2) + rt2[:3, 3]
        overlap = min(c1.max(), c2.max()) - max(c1.min(), c2.min())
        negative |= overlap < 0
        inter *= overlap
        len1 *= c1.max() - c1.min()
        len2 *= c2.max() - c2.min()
    inter = 0.0 if negative else inter
    return inter / (len1 + len2 - inter)


def monte_carlo_iou(rt1, s1, rt2, s2, rng, n=400_000):
    local = (rng.random((n, 3)) - 0.5) * s1
    world = local @ rt1[:3, :3].T + rt1[:3, 3]
    r2 = rt2[:3, :3] / np.cbrt(np.linalg.det(rt2[:3, :3]))
    back = (world - rt2[:3, 3]) @ r2 / np.cbrt(np.linalg.det(rt2[:3, :3]))
    v1 = abs(np.linalg.det(rt1[:3, :3])) * np.prod(s1)
    v2 = abs(np.linalg.det(rt2[:3, :3])) * np.prod(s2)
    inter = (np.abs(back) <= s2 / 2).all(axis=1).mean() * v1
    return inter / (v1 + v2 - inter)


# --- the IoUs --------------------------------------------------------------------------------


def test_identical_boxes_have_iou_one():
    a = rt(Rotation.from_euler("xyz", [10, 40, -20], degrees=True).as_matrix())[None]
    s = np.array([SIZES[3]])
    for sym in (False, True):
        flag = np.array([sym])
        assert nocs_iou(a, s, a, s, flag)[0] == 1.0
        assert box_iou(a, s, a, s, flag)[0] == pytest.approx(1.0, abs=1e-12)


def test_legacy_iou_matches_slow_loop_on_random_pairs():
    rng = np.random.default_rng(3)
    rots = Rotation.random(40, random_state=4).as_matrix()
    for i in range(20):
        a = rt(rots[2 * i], rng.normal([0, 0, 0.7], 0.05), scale=rng.uniform(0.5, 2))
        b = rt(rots[2 * i + 1], rng.normal([0, 0, 0.7], 0.05))
        s1, s2 = rng.uniform(0.05, 0.3, 3), rng.uniform(0.05, 0.3, 3)
        got = nocs_iou(a[None], s1[None], b[None], s2[None], np.array([False]))[0]
        assert got == pytest.approx(slow_legacy_iou(a, s1, b, s2), rel=1e-12, abs=1e-15)


def test_shifted_boxes_legacy_bug_vs_true_iou():
    # docs/design.md §12.3: two equal boxes 50 cm apart do not overlap, yet the legacy "IoU" is large.
    s = np.array([SIZES[3]])
    a, b = rt()[None], rt(translation=(0.5, 0.0, 0.7))[None]
    no = np.array([False])
    assert box_iou(a, s, b, s, no)[0] == 0.0
    assert nocs_iou(a, s, b, s, no)[0] > 0.5
    # A 10 cm shift of a laptop along the optical axis costs the legacy IoU more than the true one.
    s = np.array([SIZES[5]])
    c = rt(translation=(0.0, 0.0, 0.8))[None]
    assert nocs_iou(a, s, c, s, no)[0] < box_iou(a, s, c, s, no)[0] < 1.0


def test_rotated_pair_recovered_only_by_symmetry_sweep():
    s = np.array([SIZES[3]])  # unequal x/z extents, so a 90° yaw matters
    a, b = rt()[None], rt(ry(90))[None]
    for fn in (nocs_iou, box_iou):
        assert fn(a, s, b, s, np.array([True]))[0] == pytest.approx(1.0, abs=1e-9)
        assert fn(a, s, b, s, np.array([False]))[0] < 0.9


def test_mug_handle_visibility_switches_symmetry():
    s = SIZES[6]
    g = (6, rt(), s, 1)
    p = (6, rt(ry(90)), s, 0.9)
    visible = compute_nocs_map([frame([g], [p])])
    hidden = compute_nocs_map([frame([(6, rt(), s, 0)], [p])])
    # Hidden handle: scored by the y axis alone → rotation error 0 and IoU 1 via the sweep.
    assert hidden.pose_ap_at(5.0, 2.0, "mug") == 1.0
    assert hidden.iou_ap_at(0.75, "mug") == 1.0
    # Visible handle: a 90° error.
    assert visible.pose_ap_at(60.0, 10.0, "mug") == 0.0 and visible.pose_ap_at(None, 2.0, "mug") == 1.0
    rot, _ = pose_errors(rt(ry(90))[None], rt()[None], np.array([5]), np.array([1]))
    assert rot[0] == pytest.approx(90.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_box_iou_matches_monte_carlo(seed):
    rng = np.random.default_rng(seed)
    rots = Rotation.random(2, random_state=seed).as_matrix()
    s1, s2 = rng.uniform(0.08, 0.2, 3), rng.uniform(0.08, 0.2, 3)
    a = rt(rots[0], (0, 0, 0.7))
    b = rt(rots[1], rng.uniform(-0.03, 0.03, 3) + (0, 0, 0.7), scale=1.3)  # sRT form on one side
    exact = box_iou(a[None], s1[None], b[None], s2[None], np.array([False]))[0]
    estimate = monte_carlo_iou(a, s1, b, s2, rng)
    assert 0.05 < exact < 0.95
    assert exact == pytest.approx(estimate, rel=0.01)


def test_box_iou_hand_values_and_symmetry_of_arguments():
    unit = np.ones((1, 3))
    no = np.array([False])
    assert box_iou(rt()[None], unit, rt(translation=(0.5, 0, 0.7))[None], unit, no)[0] == pytest.approx(1 / 3)
    assert box_iou(rt()[None], unit, rt(translation=(0.5, 0.5, 0.7))[None], unit, no)[0] == pytest.approx(
        1 / 7
    )
    rng = np.random.default_rng(7)
    rots = Rotation.random(20, random_state=8).as_matrix()
    a = np.stack([rt(r, rng.normal([0, 0, 0.7], 0.04)) for r in rots[:10]])
    b = np.stack([rt(r, rng.normal([0, 0, 0.7], 0.04)) for r in rots[10:]])
    s1, s2 = rng.uniform(0.05, 0.2, (10, 3)), rng.uniform(0.05, 0.2, (10, 3))
    no = np.zeros(10, bool)
    assert np.allclose(box_iou(a, s1, b, s2, no), box_iou(b, s2, a, s1, no), atol=1e-10)
    # A common rigid motion of both boxes changes nothing.
    g = rt(Rotation.from_euler("zx", [33, -12], degrees=True).as_matrix(), (0.1, -0.2, 0.3))
    assert np.allclose(box_iou(g @ a, s1, g @ b, s2, no), box_iou(a, s1, b, s2, no), atol=1e-10)


# --- AP -------------------------------------------------------------------------------------


def test_average_precision_hand_calculation():
    # TP, FP, TP over 3 GT: precision (1, 1/2, 2/3) → monotone (1, 2/3, 2/3); recall steps 1/3, 1/3.
    ap = average_precision(np.array([[True], [False], [True]]), 3)
    assert ap[0] == pytest.approx(1 / 3 * 1 + 1 / 3 * 2 / 3, abs=1e-7)
    assert average_precision(np.zeros((0, 2), bool), 4).tolist() == [0.0, 0.0]
    assert np.isnan(average_precision(np.zeros((2, 1), bool), 0)[0])


def _random_scene(rng, n_frames=6, identity=False):
    frames = []
    for _ in range(n_frames):
        gt = []
        for cls in range(1, 7):
            r = np.eye(3) if identity else Rotation.random(random_state=rng).as_matrix()
            size = np.array(SIZES.get(cls, (0.1, 0.12, 0.14)))
            gt.append((cls, rt(r, rng.normal([0, 0, 0.8], 0.2)), size, int(rng.integers(2))))
        frames.append(gt)
    return frames


def test_perfect_predictions_score_one_except_strict_iou_one():
    rng = np.random.default_rng(0)
    for identity in (False, True):
        scenes = _random_scene(rng, identity=identity)
        frames = [frame(gt, [(c, m, s, rng.random()) for c, m, s, _ in gt]) for gt in scenes]
        for iou in ("nocs", "box"):
            m = compute_nocs_map(frames, iou=iou)
            assert (m.iou_ap[:, :-1] == 1).all() and (m.iou_ap[:, -1] == 0).all()
            # The 0° row is numerically fragile for random rotations (docs/design.md §12.10, item 3); exact for I.
            rows = slice(None) if identity else slice(1, None)
            assert np.allclose(m.pose_ap[:, rows], 1.0)


def test_no_predictions_score_zero():
    scenes = _random_scene(np.random.default_rng(1))
    m = compute_nocs_map([frame(gt, []) for gt in scenes])
    assert (m.iou_ap == 0).all() and (m.pose_ap == 0).all()
    assert compute_nocs_map([]).iou_ap.shape == (7, 101)


def test_empty_and_gt_less_categories():
    gt = [(1, rt(), SIZES[1], 1)]
    only_bottle = compute_nocs_map([frame(gt, [(1, rt(), SIZES[1], 0.9)])])
    # Five empty categories score 0 and still count in the mean.
    assert only_bottle.iou_ap_at(0.5, "bottle") == 1 and only_bottle.iou_ap_at(0.5) == pytest.approx(1 / 6)
    # A prediction of a category without GT: recall 0/0 → nan IoU-AP (and mean); pose AP 0.
    fp = compute_nocs_map([frame(gt, [(1, rt(), SIZES[1], 0.9), (3, rt(), SIZES[3], 0.5)])])
    assert np.isnan(fp.iou_ap_at(0.5, "camera")) and np.isnan(fp.iou_ap_at(0.5))
    assert fp.pose_ap_at(10.0, 10.0, "camera") == 0 and fp.pose_ap_at(10.0, 10.0) == pytest.approx(1 / 6)


def test_pose_ap_ignores_misses_and_far_false_positives():
    a, b = (1, rt(), SIZES[1], 1), (1, rt(translation=(0.5, 0.3, 1.5)), SIZES[1], 1)
    hit = (1, rt(), SIZES[1], 0.5)
    far_fp = (1, rt(translation=(-0.6, 0.4, 2.5)), SIZES[1], 0.9)
    m = compute_nocs_map([frame([a, b], [hit, far_fp])], iou="box")
    assert m.iou_ap_at(0.5, "bottle") == pytest.approx(0.25, abs=1e-7)  # rank 2 of 2, half the GT
    assert m.pose_ap_at(5.0, 2.0, "bottle") == 1.0


def test_strict_iou_and_inclusive_pose_thresholds():
    # 2^-6 m = 1.5625 cm exactly: inclusive at threshold 1.5625, fails just below.
    g = (3, rt(), SIZES[3], 1)
    p = (3, rt(translation=(0.0, 0.0, 0.7 + 2**-6)), SIZES[3], 0.9)
    p = (p[0], p[1].copy(), p[2], p[3])
    p[1][2, 3] = 0.7 + 2**-6
    g[1][2, 3] = 0.7
    m = compute_nocs_map([frame([g], [p])], shift_thresholds=[1.5625, 1.5624], degree_thresholds=[0.0])
    assert np.isclose(np.sqrt(((p[1][:3, 3] - g[1][:3, 3]) ** 2).sum()) * 100, 1.5625, rtol=0, atol=0)
    assert m.pose_ap_at(0.0, 1.5625, "camera") == 1.0 and m.pose_ap_at(0.0, 1.5624, "camera") == 0.0
    # IoU exactly 1 never passes t = 1.0 (strict), passes just below.
    m = compute_nocs_map([frame([g], [(3, rt(), SIZES[3], 0.9)])], iou_thresholds=[0.999, 1.0])
    assert m.iou_ap[2].tolist() == [1.0, 0.0]


# --- properties ------------------------------------------------------------------------------


def test_frame_order_does_not_change_any_ap():
    frames, data = load_case("noisy")
    kwargs = config_kwargs(data, "hspose")
    base = compute_nocs_map(frames, **kwargs)
    order = np.random.default_rng(5).permutation(len(frames))
    shuffled = compute_nocs_map([frames[i] for i in order], **kwargs)
    assert np.array_equal(base.iou_ap, shuffled.iou_ap, equal_nan=True)
    assert np.array_equal(base.pose_ap, shuffled.pose_ap, equal_nan=True)


@pytest.mark.parametrize("form", ["rt", "srt"])
def test_srt_and_rt_forms_give_the_same_metric(form):
    frames, data = load_case("noisy")
    kwargs = config_kwargs(data, "hspose")
    base = compute_nocs_map(frames, **kwargs)
    relabelled = copy.deepcopy(frames)
    for f in relabelled:
        for i, m in enumerate(f["pred_RTs"]):
            s = np.cbrt(np.linalg.det(m[:3, :3]))
            metric = f["pred_scales"][i] * s
            new_s = 1.0 if form == "rt" else np.linalg.norm(metric)
            f["pred_RTs"][i][:3, :3] = m[:3, :3] / s * new_s
            f["pred_scales"][i] = metric / new_s
    other = compute_nocs_map(relabelled, **kwargs)
    assert np.isclose(base.iou_ap, other.iou_ap, rtol=0, atol=1e-6, equal_nan=True).all()
    assert np.isclose(base.pose_ap, other.pose_ap, rtol=0, atol=1e-6, equal_nan=True).all()


# --- bad input -------------------------------------------------------------------------------


def _good():
    return frame([(1, rt(), SIZES[1], 1)], [(1, rt(), SIZES[1], 0.9)])


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda f: f.pop("gt_RTs"), r"frame 2: missing key\(s\) 'gt_RTs'"),
        (lambda f: f.update(pred_RTs=np.eye(4)[None, :3]), r"frame 2: key 'pred_RTs' has shape \(1, 3, 4\)"),
        (lambda f: f.update(gt_scales=np.ones((1, 2))), r"frame 2: key 'gt_scales' has shape"),
        (
            lambda f: f["pred_RTs"].__setitem__((0, 3, 0), 0.5),
            r"frame 2: key 'pred_RTs' row 0 has bottom row",
        ),
        (lambda f: f.update(gt_class_ids=np.array([7])), r"frame 2: key 'gt_class_ids' has class id 7"),
        (lambda f: f.update(pred_class_ids=np.array([0])), r"frame 2: key 'pred_class_ids' has class id 0"),
        (lambda f: f.update(pred_scores=np.array([0.5, 0.4])), r"frame 2: key 'pred_scores' has 2 rows"),
        (lambda f: f["gt_RTs"].__setitem__((0, 0, 3), np.nan), r"frame 2: key 'gt_RTs' contains non-finite"),
    ],
)
def test_bad_input_names_frame_and_key(mutate, message):
    frames = [_good(), _good(), _good()]
    mutate(frames[2])
    with pytest.raises(ValueError, match=message):
        compute_nocs_map(frames)


def test_bad_arguments():
    with pytest.raises(ValueError, match="iou must be"):
        compute_nocs_map([_good()], iou="volumetric")
    with pytest.raises(ValueError, match="not a dict|expected a dict"):
        compute_nocs_map([_good(), [1, 2]])
    m = compute_nocs_map([_good()], degree_thresholds=[5])
    with pytest.raises(ValueError, match="degree threshold 10.0 is not among"):
        m.pose_ap_at(10.0, 2.0)
