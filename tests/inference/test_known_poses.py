"""Known poses end to end: an oracle network (``pose_oracle``) that returns each object's true
normalised pose, run through every inference path — ``PoseEstimator`` (PyTorch and ONNX), the
``predict`` CLI and the stream pipeline. What comes back must be the pose the frame was rendered
with: rotation within 0.5°, translation within 2 mm, size within 1 %.

The bound is far above what the oracle reaches on exact box renders (depth rounded to 1 mm) and
far below what a slip in the frame path gives: swapping the principal point's coordinates moves
the cloud by (cx - cy) / f · z ≈ 10 cm, a centring sign error by the whole centroid, a mean size
from the other table by millimetres to centimetres.
"""

import json

import numpy as np
import pytest
import torch
from inference_helpers import instance_id_image, render_boxes
from PIL import Image
from pose_oracle import KNOWN_OBJECTS, known_scene, oracle_model, rotation_error_deg

import hspose.checkpoint
from hspose.categories import category_id
from hspose.cli import main
from hspose.data.preprocess import frame_object_points
from hspose.geometry.camera import REAL275
from hspose.geometry.image_boxes import bbox_from_mask
from hspose.inference import PoseEstimator

ROTATION_DEG, TRANSLATION_M, SIZE_RELATIVE = 0.5, 0.002, 0.01


def assert_known_poses(rotations, translations, sizes, categories, objects=KNOWN_OBJECTS):
    truth = {o[0]: o for o in objects}
    assert sorted(categories) == sorted(truth), "every object must come back"
    for rotation, translation, size, name in zip(rotations, translations, sizes, categories):
        _, true_rotation, centre, extents = truth[name]
        assert rotation_error_deg(rotation, true_rotation) < ROTATION_DEG, name
        assert np.abs(np.asarray(translation) - centre).max() < TRANSLATION_M, name
        assert np.abs(np.asarray(size) / np.asarray(extents) - 1).max() < SIZE_RELATIVE, name


def assert_frame_poses(poses, objects=KNOWN_OBJECTS):
    assert not poses.skipped
    assert_known_poses([p.rotation for p in poses], [p.translation for p in poses], [p.size for p in poses],
                       [objects[i][0] for i in poses.indices], objects)
    names = [objects[i][0] for i in poses.indices]
    assert [p.category for p in poses] == [category_id(n) for n in names]


@pytest.fixture(scope="module")
def oracle():
    return oracle_model(KNOWN_OBJECTS)


@pytest.fixture(scope="module")
def known():
    return known_scene()


def shifted(objects, offset):
    """The objects moved by ``offset`` (m): the oracle knows rotations and extents, not positions."""
    return [(n, r, tuple(np.add(c, offset)), e) for n, r, c, e in objects]


def test_estimator_with_the_oracle_recovers_every_known_pose(oracle, known):
    estimator = PoseEstimator.from_model(oracle)
    assert_frame_poses(estimator.estimate(known["depth"], REAL275, known["masks"], known["categories"]))
    # metres as float depth, explicit crop boxes, masks in another order: the same poses
    order = [4, 2, 0, 5, 1, 3]
    masks = known["masks"][order]
    bboxes = np.stack([bbox_from_mask(m) for m in masks])
    poses = estimator.estimate(known["depth"].astype(np.float32) / 1000, REAL275.as_matrix(), masks,
                               [known["categories"][i] for i in order], depth_scale=1.0, bboxes=bboxes,
                               frame_index=3)
    assert_frame_poses(poses, [KNOWN_OBJECTS[i] for i in order])


def test_estimator_with_the_oracle_follows_objects_that_move(oracle):
    objects = shifted(KNOWN_OBJECTS, (0.03, -0.02, 0.15))
    depth, masks = render_boxes(objects)
    poses = PoseEstimator.from_model(oracle).estimate(depth, "real275", masks, [o[0] for o in objects])
    assert_frame_poses(poses, objects)


def test_the_oracle_sees_only_the_centred_cloud(oracle, known):
    """The oracle is no short cut: a cloud handed to the network 5 cm off gives a pose 5 cm off,
    as it would for a trained network (so a back-projection or centring slip cannot hide)."""
    points, kept, _ = frame_object_points(known["depth"], REAL275, known["masks"], None, 1028,
                                          np.random.default_rng(0))
    category = torch.tensor([0, 1, 2, 3, 4, 5])[kept]
    offset = torch.tensor([0.05, -0.03, 0.02])
    with torch.inference_mode():
        base = oracle(torch.from_numpy(points).float(), category)
        moved = oracle(torch.from_numpy(points).float() + offset, category)
    np.testing.assert_allclose((moved.translation - base.translation).numpy(), np.tile(offset, (6, 1)), atol=1e-5)
    np.testing.assert_allclose(moved.rotation.numpy(), base.rotation.numpy(), atol=1e-6)
    assert_known_poses(base.rotation.numpy(), base.translation.numpy(), base.size.numpy(),
                       [KNOWN_OBJECTS[i][0] for i in kept])


def _write_frame(folder, depth, masks):
    Image.fromarray(depth).save(folder / "0000_depth.png")
    ids = instance_id_image(masks, range(10, 10 + len(masks)), background=0)
    Image.fromarray(ids).save(folder / "0000_mask.png")
    K = REAL275
    (folder / "K.json").write_text(json.dumps({"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy}))


def test_predict_cli_with_the_oracle_writes_the_known_poses(oracle, known, tmp_path, monkeypatch):
    _write_frame(tmp_path, known["depth"], known["masks"])
    checkpoint = tmp_path / "oracle.pt"
    checkpoint.write_bytes(b"stands for the oracle")  # load_model is replaced below
    monkeypatch.setattr(hspose.checkpoint, "load_model", lambda path, device="cpu": oracle)
    out = tmp_path / "poses.json"
    assert main(["predict", "--depth", str(tmp_path / "0000_depth.png"), "--intrinsics", str(tmp_path / "K.json"),
                 "--masks", str(tmp_path / "0000_mask.png"), "--categories", *known["categories"],
                 "--checkpoint", str(checkpoint), "--out", str(out)]) == 0
    objects = json.loads(out.read_text())["objects"]
    assert [o["instance_id"] for o in objects] == [10, 11, 12, 13, 14, 15]
    assert_known_poses([o["rotation"] for o in objects], [o["translation"] for o in objects],
                       [o["size"] for o in objects], [o["category"] for o in objects])
    # the box corners written beside the pose are the known box's corners
    for o, (_, rotation, centre, extents) in zip(objects, KNOWN_OBJECTS):
        corners = np.array(o["corners_camera"])
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        truth = (signs * np.asarray(extents) / 2) @ rotation.T + centre
        distance = np.linalg.norm(corners[:, None] - truth[None], axis=-1).min(axis=1)
        assert distance.max() < 2 * TRANSLATION_M


PALETTE = [(200, 30, 30), (30, 200, 30), (30, 30, 200), (200, 200, 30), (200, 30, 200), (30, 200, 200)]
STUB = f"""
import numpy as np
from hspose.detect import Detections

PALETTE = {PALETTE!r}
CATEGORIES = {[o[0] for o in KNOWN_OBJECTS]!r}

def detect(color):
    masks = np.stack([(color == np.array(c, np.uint8)).all(axis=2) for c in PALETTE])
    return Detections(masks, CATEGORIES, np.full(len(CATEGORIES), 0.9))
"""


def test_stream_with_the_oracle_tracks_the_known_poses(oracle, tmp_path, monkeypatch):
    frames = tmp_path / "frames"
    frames.mkdir()
    moves = [(0.0, 0.0, 0.0), (0.01, 0.0, 0.02), (0.02, -0.01, 0.04)]
    for step, offset in enumerate(moves):
        depth, masks = render_boxes(shifted(KNOWN_OBJECTS, offset))
        color = np.full((*depth.shape, 3), 90, np.uint8)
        for mask, c in zip(masks, PALETTE):
            color[mask] = c
        Image.fromarray(depth).save(frames / f"{step}_depth.png")
        Image.fromarray(color).save(frames / f"{step}_color.png")
    K = REAL275
    (frames / "intrinsics.json").write_text(json.dumps({"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy}))
    (tmp_path / "stub_detector.py").write_text(STUB)
    checkpoint = tmp_path / "oracle.pt"
    checkpoint.write_bytes(b"stands for the oracle")
    monkeypatch.setattr(hspose.checkpoint, "load_model", lambda path, device="cpu": oracle)
    out = tmp_path / "lines.jsonl"
    assert main(["predict", "--stream", str(frames), "--detector", f"{tmp_path / 'stub_detector.py'}:detect",
                 "--checkpoint", str(checkpoint), "--out", str(out), "--track"]) == 0
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["frame"] for r in lines] == ["0", "1", "2"]
    for record, offset in zip(lines, moves):
        objects = record["objects"]
        raw = [o["raw"] for o in objects]
        assert_known_poses([r["rotation"] for r in raw], [r["translation"] for r in raw], [r["size"] for r in raw],
                           [o["category"] for o in objects], shifted(KNOWN_OBJECTS, offset))
        assert [o["track_id"] for o in objects] == list(range(6))


@pytest.mark.slow  # tracing and optimising the graph takes about a minute on 2 cores
def test_onnx_estimator_with_the_oracle_recovers_every_known_pose(oracle, known, tmp_path):
    """The oracle heads are plain tensor code, so the whole HSPose forward around them (centring,
    de-normalisation, the rotation assembly) is traced into the graph as for a real network."""
    from hspose.export import build_onnx  # onnx, onnxscript and onnxruntime are dev dependencies

    path = tmp_path / "oracle.onnx"
    path.write_bytes(build_onnx(oracle))
    estimator = PoseEstimator.from_onnx(path)
    assert_frame_poses(estimator.estimate(known["depth"], "real275", known["masks"], known["categories"]))
    # and through the CLI, which picks the ONNX runtime by the file's suffix
    _write_frame(tmp_path, known["depth"], known["masks"])
    out = tmp_path / "poses.json"
    assert main(["predict", "--depth", str(tmp_path / "0000_depth.png"), "--intrinsics", "real275",
                 "--masks", str(tmp_path / "0000_mask.png"), "--categories", *known["categories"],
                 "--checkpoint", str(path), "--out", str(out)]) == 0
    objects = json.loads(out.read_text())["objects"]
    assert_known_poses([o["rotation"] for o in objects], [o["translation"] for o in objects],
                       [o["size"] for o in objects], [o["category"] for o in objects])
