import json
import pickle

import numpy as np
import pytest
from inference_helpers import CATEGORIES, instance_id_image, saved_small_model
from PIL import Image

from hspose.categories import category_id
from hspose.cli import main
from hspose.geometry.camera import REAL275
from hspose.geometry.image_boxes import bbox_from_mask
from hspose.inference import PoseEstimator


@pytest.fixture(scope="module")
def files(tmp_path_factory, scene):
    folder = tmp_path_factory.mktemp("predict")
    model, checkpoint = saved_small_model(folder)
    Image.fromarray(scene["depth"]).save(folder / "0000_depth.png")
    ids = instance_id_image(scene["masks"], range(1, 2 * len(scene["masks"]), 2))  # ids 1, 3, 5, 7, 9
    Image.fromarray(ids).save(folder / "0000_mask.png")
    Image.fromarray(np.full((*scene["depth"].shape, 3), 90, np.uint8)).save(folder / "0000_color.png")
    (folder / "K.json").write_text(json.dumps({"fx": REAL275.fx, "fy": REAL275.fy, "cx": REAL275.cx,
                                                "cy": REAL275.cy}))
    return folder, checkpoint, model


def test_predict_single_frame_json_and_overlay(files, scene):
    folder, checkpoint, model = files
    out, viz = folder / "poses.json", folder / "overlay.png"
    assert main(["predict", "--depth", str(folder / "0000_depth.png"), "--intrinsics", str(folder / "K.json"),
                 "--masks", str(folder / "0000_mask.png"), "--categories", *CATEGORIES, "--checkpoint",
                 str(checkpoint), "--out", str(out), "--color", str(folder / "0000_color.png"),
                 "--viz", str(viz)]) == 0
    data = json.loads(out.read_text())
    assert [o["instance_id"] for o in data["objects"]] == [1, 3, 5, 7, 9]
    assert [o["category"] for o in data["objects"]] == CATEGORIES
    expected = PoseEstimator.from_model(model).estimate(scene["depth"], REAL275, scene["masks"], CATEGORIES)
    for obj, pose in zip(data["objects"], expected):
        assert obj["category_id"] == category_id(obj["category"]) and obj["score"] == 1.0
        np.testing.assert_allclose(obj["rotation"], pose.rotation, atol=1e-12)
        np.testing.assert_allclose(obj["translation"], pose.translation, atol=1e-12)
        corners = np.array(obj["corners_camera"])
        assert corners.shape == (8, 3)
        np.testing.assert_allclose(corners.mean(0), pose.translation, atol=1e-9)
        uv = np.array(obj["corners_image"], dtype=float)
        K = REAL275.as_matrix()
        np.testing.assert_allclose(uv[:, 0], K[0, 0] * corners[:, 0] / corners[:, 2] + K[0, 2], rtol=1e-9)
    image = np.asarray(Image.open(viz))
    assert image.shape == (480, 640, 3) and (image != 90).any()  # boxes drawn on the colour image


def test_predict_explicit_ids_and_detections_pickle(files, scene):
    folder, checkpoint, _ = files
    out = folder / "some.json"
    assert main(["predict", "--depth", str(folder / "0000_depth.png"), "--intrinsics", "real275",
                 "--masks", str(folder / "0000_mask.png"), "--categories", "9=mug", "3=bowl",
                 "--checkpoint", str(checkpoint), "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert [(o["instance_id"], o["category"]) for o in data["objects"]] == [(3, "bowl"), (9, "mug")]

    det = folder / "results.pkl"
    masks = scene["masks"].copy()
    masks[2] = False  # an empty detection is reported as skipped
    with open(det, "wb") as f:
        pickle.dump({"pred_class_ids": np.array([category_id(c) + 1 for c in CATEGORIES]),
                     "pred_scores": np.linspace(0.9, 0.5, 5), "pred_masks": np.moveaxis(masks, 0, 2),
                     "pred_bboxes": np.stack([bbox_from_mask(m) if m.any() else [0, 0, 1, 1] for m in masks])}, f)
    assert main(["predict", "--depth", str(folder / "0000_depth.png"), "--intrinsics", "real275", "--detections",
                 str(det), "--checkpoint", str(checkpoint), "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert [o["detection"] for o in data["objects"]] == [0, 1, 3, 4]
    assert data["objects"][0]["score"] == pytest.approx(0.9)
    assert data["skipped"][0] == {"detection": 2, "category": "camera", "reason": "empty mask"}


def test_predict_directory(files, tmp_path):
    folder, checkpoint, _ = files
    depth_dir, mask_dir = tmp_path / "depth", tmp_path / "masks"
    depth_dir.mkdir()
    mask_dir.mkdir()
    for name in ("a", "b"):
        (depth_dir / f"{name}.png").write_bytes((folder / "0000_depth.png").read_bytes())
        (mask_dir / f"{name}.png").write_bytes((folder / "0000_mask.png").read_bytes())
    out = tmp_path / "all.json"
    assert main(["predict", "--depth-dir", str(depth_dir), "--intrinsics", "real275", "--masks", str(mask_dir),
                 "--categories", *CATEGORIES, "--checkpoint", str(checkpoint), "--out", str(out),
                 "--viz", str(tmp_path / "viz")]) == 0
    frames = json.loads(out.read_text())["frames"]
    assert [f["frame"] for f in frames] == ["a", "b"] and all(len(f["objects"]) == 5 for f in frames)
    # frame i is seeded as evaluation frame i: same input, different draws
    assert frames[0]["objects"][0]["rotation"] != frames[1]["objects"][0]["rotation"]
    assert sorted(p.name for p in (tmp_path / "viz").iterdir()) == ["a.png", "b.png"]


@pytest.mark.parametrize("extra, message", [
    (["--categories", "mug"], "5 instance ids .* but 1 categories"),
    (["--categories", *CATEGORIES[:4], "teapot"], "unknown category 'teapot'"),
    (["--categories", "4=mug"], r"instance ids \[4\] named in --categories are not in the mask"),
])
def test_predict_bad_inputs(files, caplog, extra, message):
    folder, checkpoint, _ = files
    assert main(["predict", "--depth", str(folder / "0000_depth.png"), "--intrinsics", "real275", "--masks",
                 str(folder / "0000_mask.png"), "--checkpoint", str(checkpoint), "--out",
                 str(folder / "x.json"), *extra]) == 2
    assert caplog.records and __import__("re").search(message, caplog.records[-1].getMessage())
