"""Known poses through ``evaluate_model`` / ``frame_result``: an oracle model that answers every
detection's cloud with the pose of the ground-truth object the cloud lies in, on the prepared
synthetic test split, with the ground-truth masks and with detection pickles (a missed and a
spurious detection among them). The AP tables are computed by hand."""

import json
import pickle
import types

import numpy as np
import pytest
import torch
from engine_helpers import tiny_overrides
from known_poses import assert_pose_ap, expected_pose_ap, move, turn
from torch import nn

from hspose.categories import CATEGORY_NAMES
from hspose.cli import main
from hspose.config import load_config
from hspose.data.datasets import EvalDataset
from hspose.data.layout import MASK, frame_file
from hspose.data.nocs import read_label, read_mask
from hspose.data.preprocess import bbox_from_mask
from hspose.engine.evaluate import evaluate_model

MEAN = 6
CAMERA = CATEGORY_NAMES.index("camera")
# A cloud counts as lying in a ground-truth box when this share of its points is inside the box
# grown by 5 % (sensor noise and mask edges put a few points outside).
INSIDE_SHARE, GROWTH = 0.8, 1.05


class GroundTruthOracle(nn.Module):
    """Answers each cloud with the (optionally perturbed) pose of the ground-truth object of its
    category that holds most of its points, across every frame given; a cloud in no such box
    (a spurious detection) gets a box at (5, 5, 10) m. That overlaps nothing, even by the legacy
    NOCS IoU, which is positive for many disjoint boxes but 0 when a corner's coordinate range
    misses the other's (every coordinate here is above 4.9 m, the scenes' below 2 m)."""

    def __init__(self, frames, perturb=None):
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(1))  # evaluate_model reads the device from it
        self.config = types.SimpleNamespace(pool_rate=4)
        self.truth = []
        for frame in frames:
            scale = np.cbrt(np.linalg.det(frame.gt_RTs[:, :3, :3]))
            for k, category in enumerate(frame.gt_class_ids - 1):
                self.truth.append((int(category), frame.gt_RTs[k, :3, :3] / scale[k], frame.gt_RTs[k, :3, 3],
                                   frame.gt_scales[k] * scale[k]))
        self.perturb = perturb
        self.answers = {"matched": 0, "spurious": 0}

    def forward(self, points, category, generator=None, neighbors=None, **_):
        rotations, translations, sizes = [], [], []
        for cloud, c in zip(points.double().numpy(), category.tolist()):
            shares = [(np.abs((cloud - t) @ r / (s / 2)) <= GROWTH).all(axis=1).mean() if k == c else 0.0
                      for k, r, t, s in self.truth]
            best = int(np.argmax(shares))
            if shares[best] >= INSIDE_SHARE:
                assert sorted(shares)[-2] < INSIDE_SHARE, "a cloud lies in two ground-truth boxes"
                _, r, t, s = self.truth[best]
                if self.perturb is not None:
                    r, t, s = self.perturb(r, t, s, c)
                self.answers["matched"] += 1
            else:
                r, t, s = np.eye(3), np.array([5.0, 5.0, 10.0]), np.full(3, 0.1)
                self.answers["spurious"] += 1
            rotations.append(r)
            translations.append(t)
            sizes.append(s)
        as_tensor = lambda a: torch.as_tensor(np.array(a), dtype=torch.float32)  # noqa: E731
        return types.SimpleNamespace(rotation=as_tensor(rotations), translation=as_tensor(translations),
                                     size=as_tensor(sizes))


@pytest.fixture(scope="module")
def test_frames(synthetic_root):
    frames = [EvalDataset(synthetic_root, "real_test", use_gt_masks=True)[i] for i in range(3)]
    classes = [set(f.gt_class_ids.tolist()) for f in frames]
    # The fixture's three test frames each hold one object of five categories, no bowl.
    assert classes == [{1, 3, 4, 5, 6}] * 3
    return frames


def categories_with_truth(frames):
    return sorted({int(c) - 1 for f in frames for c in f.gt_class_ids})


def test_ground_truth_poses_score_100_through_evaluate_model(synthetic_root, tmp_path, test_frames):
    config = load_config(None, tiny_overrides(synthetic_root, tmp_path))
    oracle = GroundTruthOracle(test_frames)
    results = tmp_path / "results"
    run = evaluate_model(oracle, config, split="real_test", detections=None, results_dir=results)
    assert oracle.answers == {"matched": 15, "spurious": 0}
    present = categories_with_truth(test_frames)
    for metrics in (run["metrics"], run["box_metrics"]):
        for category in range(6):
            iou_row = metrics.iou_ap[category]
            if category in present:
                assert (iou_row[:-1] == 1).all() and iou_row[-1] == 0, CATEGORY_NAMES[category]
                assert_pose_ap(metrics, category, expected_pose_ap(metrics, 0.0, 0.0), 0.0, 0.0)
            else:  # no ground truth and no prediction of a bowl: AP 0, and it still counts in the mean
                assert (iou_row == 0).all() and (metrics.pose_ap[category] == 0).all()
        summary = metrics.summary()
        assert all(v == pytest.approx(5 / 6, abs=1e-12) for v in summary["mean"].values() if v != 0)
        assert summary["mean"]["10°5cm"] == pytest.approx(5 / 6, abs=1e-12)
    # The result files frame_result wrote score the same through evaluate-results.
    assert sorted(p.name for p in results.iterdir()) == [f"results_test_scene_1_{i:04d}.pkl" for i in range(3)]
    with open(results / "results_test_scene_1_0000.pkl", "rb") as handle:
        first = pickle.load(handle)
    np.testing.assert_allclose(first["pred_RTs"][:, :3, 3], test_frames[0].gt_RTs[:, :3, 3], atol=1e-6)
    assert main(["evaluate-results", str(results), "--out", str(tmp_path / "report")]) == 0
    scored = json.loads((tmp_path / "report" / "metrics.json").read_text())
    np.testing.assert_allclose(np.array(scored["nocs"]["pose_ap"], dtype=float), run["metrics"].pose_ap, atol=1e-7)


@pytest.mark.parametrize(("name", "perturb", "rotation_deg", "shift_cm"),
                         [("7° about x", turn("x", 7.0), 7.0, 0.0), ("3 cm along y", move("y", 0.03), 0.0, 3.0)])
def test_perturbed_poses_through_evaluate_model(synthetic_root, tmp_path, test_frames, name, perturb, rotation_deg,
                                                shift_cm):
    config = load_config(None, tiny_overrides(synthetic_root, tmp_path))
    run = evaluate_model(GroundTruthOracle(test_frames, perturb), config, split="real_test", detections=None)
    metrics = run["metrics"]
    for category in categories_with_truth(test_frames):
        assert_pose_ap(metrics, category, expected_pose_ap(metrics, rotation_deg, shift_cm), rotation_deg, shift_cm)
    assert_pose_ap(metrics, MEAN, 5 / 6 * expected_pose_ap(metrics, rotation_deg, shift_cm), rotation_deg, shift_cm,
                   atol=1e-12)


def background_patch(occupied, side=40):
    """A side × side mask on the background, at least ``side`` pixels from every object pixel."""
    height, width = occupied.shape
    for y in range(height - side, -1, -side):  # from the bottom: the table, which has depth
        for x in range(0, width - side + 1, side):
            if not occupied[max(0, y - side):y + 2 * side, max(0, x - side):x + 2 * side].any():
                patch = np.zeros_like(occupied)
                patch[y:y + side, x:x + side] = True
                return patch
    raise AssertionError("no free background patch in the frame")


def write_detections(root, folder, frames, drop=(), spurious=None):
    """One DualPoseNet-style pickle per frame from the ground-truth masks (score 0.9 - 0.1 k),
    leaving out ``drop`` [(frame, object)] and adding ``spurious`` = (frame, class id, score): a
    40 × 40 patch of the background, far from every object."""
    folder.mkdir(parents=True)
    for index, frame in enumerate(frames):
        rel = frame.frame
        label = read_label(frame_file(root, "Real", rel, "_label.pkl"))
        ids = read_mask(frame_file(root, "Real", rel, MASK))
        masks = [ids == i for i in label["instance_ids"]]
        classes = list(label["class_ids"])
        scores = [0.9 - 0.1 * k for k in range(len(masks))]
        for f, k in sorted(drop, reverse=True):
            if f == index:
                del masks[k], classes[k], scores[k]
        if spurious is not None and spurious[0] == index:
            masks.append(background_patch(np.any(masks, axis=0)))
            classes.append(spurious[1])
            scores.append(spurious[2])
        stack = np.stack(masks, axis=-1).astype(np.uint8)
        data = {"pred_class_ids": np.array(classes), "pred_scores": np.array(scores),
                "pred_bboxes": np.stack([bbox_from_mask(m) for m in masks]), "pred_masks": stack}
        parts = rel.split("/")
        (folder / f"results_test_{parts[-2]}_{parts[-1]}.pkl").write_bytes(pickle.dumps(data))


def test_detection_pickles_with_a_missed_and_a_spurious_camera(synthetic_root, tmp_path, test_frames):
    config = load_config(None, tiny_overrides(synthetic_root, tmp_path))
    detections = tmp_path / "detections" / "REAL275"
    # The camera of frame 1 is missed, and frame 0 gets a spurious camera with the highest score.
    camera_index = list(test_frames[1].gt_class_ids).index(CAMERA + 1)
    write_detections(synthetic_root, detections, test_frames, drop=[(1, camera_index)],
                     spurious=(0, CAMERA + 1, 0.99))
    oracle = GroundTruthOracle(test_frames)
    run = evaluate_model(oracle, config, split="real_test", detections=detections.parent)
    assert oracle.answers == {"matched": 14, "spurious": 1}
    for metrics in (run["metrics"], run["box_metrics"]):
        assert metrics.num_gt[CAMERA] == 3 and metrics.num_pred[CAMERA] == 3
        # Camera IoU AP: FP (0.99), then 2 TP, over 3 GT: precision 1/2, 2/3 at recall 1/3, 2/3;
        # the monotone envelope is 2/3 at both, so AP = 1/3 · 2/3 + 1/3 · 2/3 = 4/9.
        camera = metrics.iou_ap[CAMERA]
        np.testing.assert_allclose(camera[:-1], 4 / 9, rtol=0, atol=1e-7)
        assert camera[-1] == 0
        # Pose AP only counts the pairs matched at IoU > 0.1 (the reference's rule): the missed
        # ground truth and the spurious detection are both outside it, so the camera scores 1.
        assert_pose_ap(metrics, CAMERA, expected_pose_ap(metrics, 0.0, 0.0), 0.0, 0.0)
        for category in set(categories_with_truth(test_frames)) - {CAMERA}:
            assert (metrics.iou_ap[category][:-1] == 1).all(), CATEGORY_NAMES[category]
        assert metrics.iou_ap_at(0.5) == pytest.approx((4 + 4 / 9) / 6, abs=1e-7)
