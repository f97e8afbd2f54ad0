import pickle
import re

import numpy as np
import pytest
import torch
from inference_helpers import CATEGORIES, OBJECTS, SMALL, small_model
from PIL import Image

from hspose import HSPoseConfig
from hspose.categories import category_id
from hspose.checkpoint import official_to_checkpoint, save_checkpoint
from hspose.data.datasets import EvalDataset
from hspose.geometry.camera import REAL275
from hspose.inference import PoseEstimator, frame_generator


@pytest.fixture(scope="module")
def estimator(model_d0):
    return PoseEstimator.from_model(model_d0, seed=3)


def _write_eval_frame(root, depth, masks, class_ids, scores, bboxes):
    (root / "Real" / "test" / "scene_1").mkdir(parents=True)
    Image.fromarray(depth).save(root / "Real" / "test" / "scene_1" / "0000_depth.png")
    (root / "Real" / "test_list.txt").write_text("test/scene_1/0000\n")
    det = root / "segmentation_results" / "REAL275"
    det.mkdir(parents=True)
    g = len(class_ids)
    with open(det / "results_test_scene_1_0000.pkl", "wb") as f:
        pickle.dump({"pred_class_ids": class_ids, "pred_scores": scores, "pred_bboxes": bboxes,
                     "pred_masks": np.moveaxis(masks, 0, 2).astype(np.uint8), "gt_class_ids": class_ids,
                     "gt_RTs": np.tile(np.eye(4), (g, 1, 1)), "gt_scales": np.ones((g, 3))}, f)
    return det


def test_estimate_matches_evaluation_path(tmp_path, scene, model_d0):
    """The API and EvalDataset + model on the same frame and seed give identical poses."""
    from hspose.geometry.image_boxes import bbox_from_mask

    seed = 5
    bboxes = np.stack([bbox_from_mask(m) for m in scene["masks"]])
    class_ids = np.array([category_id(c) + 1 for c in CATEGORIES])
    scores = np.linspace(0.9, 0.5, len(CATEGORIES)).astype(np.float32)
    det = _write_eval_frame(tmp_path, scene["depth"], scene["masks"], class_ids, scores, bboxes)
    dataset = EvalDataset(tmp_path, "real_test", detections_dir=det.parent, seed=seed, min_points=50,
                          intrinsics=REAL275)
    frame = dataset[0]
    with torch.inference_mode():
        out = model_d0(frame.points, frame.category, generator=frame_generator(seed, 0))

    poses = PoseEstimator.from_model(model_d0, seed=seed).estimate(
        scene["depth"], REAL275, scene["masks"], CATEGORIES, scores=scores, bboxes=bboxes)
    assert poses.indices == frame.kept.tolist() == [0, 1, 2, 3, 4]
    for i, pose in enumerate(poses):
        assert pose.category == int(frame.category[i])
        np.testing.assert_array_equal(pose.rotation, out.rotation[i].numpy())
        np.testing.assert_array_equal(pose.translation, out.translation[i].numpy())
        np.testing.assert_array_equal(pose.size, out.size[i].numpy())
        assert pose.score == pytest.approx(scores[i])
    # a later frame index of the same estimator reproduces that evaluation frame's randomness
    other = PoseEstimator.from_model(model_d0, seed=seed).estimate(
        scene["depth"], REAL275, scene["masks"], CATEGORIES, bboxes=bboxes, frame_index=1)
    assert not np.array_equal(other[0].rotation, poses[0].rotation)


def test_estimate_repeats_and_returns_valid_poses(estimator, scene):
    a = estimator.estimate(scene["depth"], scene["K"], scene["masks"], CATEGORIES)
    b = estimator.estimate(scene["depth"], scene["K"], scene["masks"], [category_id(c) for c in CATEGORIES])
    assert len(a) == 5 and a.skipped == []
    for p, q in zip(a, b):
        np.testing.assert_array_equal(p.rotation, q.rotation)
        np.testing.assert_array_equal(p.translation, q.translation)
        assert p.rotation.shape == (3, 3) and p.translation.shape == (3,) and p.size.shape == (3,)
        np.testing.assert_allclose(p.rotation @ p.rotation.T, np.eye(3), atol=1e-5)
        assert np.linalg.det(p.rotation) == pytest.approx(1.0, abs=1e-5)
    assert set(estimator.last_timings) == {"preprocess", "network", "assembly"}


def test_estimate_is_independent_of_batch_composition_except_pooling(model_a0, scene):
    """An object's input cloud does not depend on the other objects (one rng draw order aside):
    estimating the first object alone equals estimating all and reading the first."""
    est = PoseEstimator.from_model(model_a0)
    alone = est.estimate(scene["depth"], scene["K"], scene["masks"][:1], CATEGORIES[:1])
    together = est.estimate(scene["depth"], scene["K"], scene["masks"], CATEGORIES)
    np.testing.assert_allclose(alone[0].rotation, together[0].rotation, atol=1e-5)
    np.testing.assert_allclose(alone[0].translation, together[0].translation, atol=1e-6)


def test_translation_follows_the_cloud(estimator, scene):
    # the translation is a residual to the centroid: an untrained net still lands near the object
    poses = estimator.estimate(scene["depth"], scene["K"], scene["masks"], CATEGORIES)
    for pose, (_, _, centre, _) in zip(poses, OBJECTS):
        assert np.linalg.norm(pose.translation - np.asarray(centre)) < 0.5


def test_official_checkpoint_gives_the_same_poses_as_the_converted_one(tmp_path, scene):
    from official_weights import make_official_state_dict

    official = tmp_path / "model.pth"
    torch.save({"posenet_state_dict": make_official_state_dict("hspose_k20", 4), "seed": 4, "epoch": 0}, official)
    ours = save_checkpoint(tmp_path / "ours.pt", official_to_checkpoint(torch.load(official)))
    masks, cats = scene["masks"][:2], CATEGORIES[:2]
    a = PoseEstimator.from_checkpoint(official).estimate(scene["depth"], "real275", masks, cats)
    b = PoseEstimator.from_checkpoint(ours).estimate(scene["depth"], "real275", masks, cats)
    assert len(a) == 2
    for p, q in zip(a, b):
        np.testing.assert_array_equal(p.rotation, q.rotation)
        np.testing.assert_array_equal(p.translation, q.translation)
        np.testing.assert_array_equal(p.size, q.size)


def test_skipped_objects_and_invalid_depth(estimator, scene):
    depth = scene["depth"].astype(np.float32)
    masks = scene["masks"].copy()
    # object 1: only 12 pixels keep depth; the rest NaN, zero or negative
    ys, xs = np.nonzero(masks[1])
    depth[ys[12:], xs[12:]] = np.array([np.nan, 0.0, -5.0])[np.arange(len(ys) - 12) % 3]
    empty = np.zeros_like(masks[:1])
    poses = estimator.estimate(depth, scene["K"], np.concatenate([masks, empty]), CATEGORIES + ["laptop"])
    assert poses.indices == [0, 2, 3, 4]
    assert [(s.index, s.category) for s in poses.skipped] == [(1, 1), (5, 4)]
    # counted on the mask in the image, not on the resampled crop
    assert re.fullmatch(r"too few points with depth: 12 of the mask's \d+ pixels have valid depth, need at least 50",
                        poses.skipped[0].reason)
    assert poses.skipped[1].reason == "empty mask"
    for pose in poses:
        assert all(np.isfinite(a).all() for a in (pose.rotation, pose.translation, pose.size))


def test_no_objects_returns_an_empty_list(estimator, scene):
    poses = estimator.estimate(scene["depth"], scene["K"], np.zeros((0, 480, 640), bool), [])
    assert poses == [] and poses.skipped == []
    poses = estimator.estimate(scene["depth"], scene["K"], np.zeros((2, 480, 640), bool), ["mug", "can"])
    assert poses == [] and [s.reason for s in poses.skipped] == ["empty mask", "empty mask"]


def test_metres_and_float_depth_give_the_same_poses(estimator, scene):
    a = estimator.estimate(scene["depth"], scene["K"], scene["masks"], CATEGORIES)
    b = estimator.estimate(scene["depth"].astype(np.float64) / 1000, scene["K"], scene["masks"], CATEGORIES,
                           depth_scale=1.0)
    for p, q in zip(a, b):
        np.testing.assert_allclose(p.translation, q.translation, atol=1e-5)


H, W = 480, 640
GOOD = dict(depth=np.full((H, W), 700, np.uint16), K="real275", masks=np.ones((1, H, W), bool), categories=["mug"])
BAD_INPUTS = [
    (dict(depth=np.zeros((H, W), np.uint16)), "depth has no valid pixel"),
    (dict(depth=np.full((H, W), np.nan, np.float32)), "depth has no valid pixel"),
    (dict(depth=np.full((H, W), -1.0)), "depth has no valid pixel"),
    (dict(depth=np.zeros((H, W, 3), np.uint16)), r"depth must be \(H, W\)"),
    (dict(depth=np.ones((H, W), bool)), "depth must be an integer or float image"),
    (dict(depth=np.full((H, W), "7")), "depth must be an integer or float image"),
    (dict(masks=np.ones((1, 240, 320), bool)), r"masks must be \(M, 480, 640\)"),
    (dict(masks=np.ones((H, W), bool)), r"masks must be \(M, 480, 640\)"),
    (dict(masks=np.ones((1, H, W), np.uint8)), "masks must be bool, got dtype uint8"),
    (dict(categories=["teapot"]), r"categories\[0\]: unknown category 'teapot'"),
    (dict(categories=[6]), r"categories\[0\]: category id 6 out of range"),
    (dict(categories=[1.5]), r"categories\[0\]: category must be an int id or a name"),
    (dict(categories=["mug", "can"]), "got 2 categories for 1 masks"),
    (dict(K=np.zeros((3, 3))), "last row must be"),
    (dict(K=np.diag([0.0, 500.0, 1.0])), "not invertible"),
    (dict(K=np.eye(2)), r"K must be a \(3, 3\) matrix"),
    (dict(K=np.full((3, 3), np.nan)), "K contains NaN"),
    (dict(K="kinect"), "unknown intrinsics 'kinect'"),
    (dict(depth_scale=0.0), "depth_scale must be a positive number"),
    (dict(depth_scale=float("nan")), "depth_scale must be a positive number"),
    (dict(scores=[0.5, 0.1]), r"scores must have shape \(1,\)"),
    (dict(scores=[np.nan]), "scores contains NaN"),
    (dict(bboxes=[[0, 0, 10]]), r"bboxes must have shape \(1, 4\)"),
]


@pytest.mark.parametrize("bad, message", BAD_INPUTS, ids=[m for _, m in BAD_INPUTS])
def test_bad_inputs_raise_clear_errors(estimator, bad, message):
    with pytest.raises(ValueError, match=message):
        estimator.estimate(**{**GOOD, **bad})


def test_good_baseline_of_the_bad_input_matrix(estimator):
    # the matrix above differs from this valid call in one argument each
    poses = estimator.estimate(**GOOD)
    assert len(poses) == 1 and poses[0].category == category_id("mug")


def test_constructor_checks(model_d0):
    with pytest.raises(ValueError, match="below the network's minimum"):
        PoseEstimator.from_model(model_d0, num_points=16)
    with pytest.raises(ValueError, match="min_points must be >= 1"):
        PoseEstimator.from_model(model_d0, min_points=0)
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        PoseEstimator.from_checkpoint("/nonexistent/model.pt")


def test_warmup_runs_and_leaves_results_unchanged(scene):
    est = PoseEstimator.from_model(small_model("B0"))
    before = est.estimate(scene["depth"], scene["K"], scene["masks"][:1], CATEGORIES[:1])
    est.warmup()
    after = est.estimate(scene["depth"], scene["K"], scene["masks"][:1], CATEGORIES[:1])
    np.testing.assert_array_equal(before[0].rotation, after[0].rotation)


def test_small_config_is_what_the_fixtures_use(model_d0):
    assert model_d0.config == HSPoseConfig.preset("D0", **SMALL)
