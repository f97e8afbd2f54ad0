import json
import pickle

import numpy as np
import pytest
from PIL import Image

from hspose.data import nocs
from hspose.data.images import load_depth
from hspose.data.nocs import intrinsics_for
from hspose.geometry.camera import CAMERA25, REAL275, Intrinsics, backproject


def test_real_uint16_depth_round_trip(tmp_path):
    depth = np.arange(480 * 640, dtype=np.uint32).reshape(480, 640) % 65000
    Image.fromarray(depth.astype(np.uint16)).save(tmp_path / "d.png")
    out = load_depth(tmp_path / "d.png")
    assert out.dtype == np.uint16 and np.array_equal(out, depth)


def test_camera_encoded_depth_g256_plus_r_and_32001_is_none(tmp_path):
    depth = np.array([[0, 1, 255, 256], [1234, 32001, 40000, 65535]], dtype=np.int64)
    rgb = np.zeros((2, 4, 3), dtype=np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = depth % 256, depth // 256, 77  # B channel is ignored
    Image.fromarray(rgb).save(tmp_path / "d.png")
    out = load_depth(tmp_path / "d.png")  # no OverflowError on numpy 2
    expected = depth.copy()
    expected[expected == 32001] = 0
    assert out.dtype == np.uint16 and np.array_equal(out, expected)


def test_intrinsics_json_and_defaults(tmp_path):
    assert REAL275.as_matrix()[0, 0] == 591.0125 and CAMERA25.cy == 239.5
    (tmp_path / "intrinsics.json").write_text(json.dumps({"fx": 500, "fy": 501, "cx": 320, "cy": 240}))
    assert intrinsics_for(tmp_path, "Real") == Intrinsics(500, 501, 320, 240)
    (tmp_path / "intrinsics.json").write_text(json.dumps({"Real": {"K": [[1, 0, 2], [0, 3, 4], [0, 0, 1]]}}))
    assert Intrinsics.from_json(tmp_path / "intrinsics.json", "Real") == Intrinsics(1, 3, 2, 4)
    assert intrinsics_for(tmp_path / "none", "CAMERA") == CAMERA25
    (tmp_path / "intrinsics.json").write_text("{")
    with pytest.raises(ValueError, match="intrinsics.json"):
        intrinsics_for(tmp_path, "Real")


def test_backproject_against_formula():
    depth = np.zeros((4, 5))
    depth[1, 2], depth[3, 4], depth[0, 0] = 0.5, 1.5, np.nan
    K = np.array([[100.0, 0, 2], [0, 200.0, 1], [0, 0, 1]])
    pts = backproject(depth, K)
    assert np.allclose(
        pts, [[(2 - 2) * 0.5 / 100, (1 - 1) * 0.5 / 200, 0.5], [(4 - 2) * 1.5 / 100, 2 * 1.5 / 200, 1.5]]
    )


def test_mask_coord_meta_readers(tmp_path):
    ids = np.full((3, 4), 255, dtype=np.uint8)
    ids[1, 1] = 2
    rgb = np.zeros((3, 4, 3), dtype=np.uint8)
    rgb[..., 0] = ids  # OpenCV channel 2 = R
    Image.fromarray(rgb).save(tmp_path / "m.png")
    assert np.array_equal(nocs.read_mask(tmp_path / "m.png"), ids)
    coord = np.zeros((3, 4, 3), dtype=np.uint8)
    coord[0, 0] = (255, 0, 51)
    Image.fromarray(coord).save(tmp_path / "c.png")
    c = nocs.read_coord(tmp_path / "c.png")
    assert np.allclose(c[0, 0], [1.0, 0.0, 1 - 51 / 255])
    (tmp_path / "meta.txt").write_text("1 6 mug_daniel_norm\n2 3 02942699 abc123\n\n")
    meta = nocs.read_meta(tmp_path / "meta.txt")
    assert meta[0] == nocs.MetaEntry(1, 6, "mug_daniel_norm") and meta[1].model_name == "abc123"
    (tmp_path / "bad.txt").write_text("1 x\n")
    with pytest.raises(ValueError, match="bad.txt:1"):
        nocs.read_meta(tmp_path / "bad.txt")


def test_png_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing_depth.png"):
        load_depth(tmp_path / "missing_depth.png")
    Image.fromarray(np.zeros((64, 64), dtype=np.uint16) + 7).save(tmp_path / "full.png")
    data = (tmp_path / "full.png").read_bytes()
    (tmp_path / "trunc_depth.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="trunc_depth.png"):
        load_depth(tmp_path / "trunc_depth.png")
    (tmp_path / "junk_mask.png").write_bytes(b"not a png at all")
    with pytest.raises(ValueError, match="junk_mask.png"):
        nocs.read_mask(tmp_path / "junk_mask.png")


def test_pickle_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="none_label.pkl"):
        nocs.read_label(tmp_path / "none_label.pkl")
    full = pickle.dumps({"a": np.zeros(100)})
    (tmp_path / "t_label.pkl").write_bytes(full[:20])
    with pytest.raises(ValueError, match="t_label.pkl.*truncated"):
        nocs.read_label(tmp_path / "t_label.pkl")
    (tmp_path / "c_label.pkl").write_bytes(b"\x80\x04garbage")
    with pytest.raises(ValueError, match="c_label.pkl"):
        nocs.read_label(tmp_path / "c_label.pkl")
    (tmp_path / "k_label.pkl").write_bytes(pickle.dumps({"class_ids": [1]}))
    with pytest.raises(ValueError, match="k_label.pkl.*lacks"):
        nocs.read_label(tmp_path / "k_label.pkl")


def test_detection_pickle_layout(tmp_path):
    masks = np.zeros((6, 8, 2), dtype=np.uint8)
    masks[1:3, 1:3, 0] = 1
    data = {
        "pred_class_ids": np.array([1, 6]),
        "pred_bboxes": np.array([[1, 1, 3, 3], [0, 0, 1, 1]]),
        "pred_scores": np.array([0.9, 0.4]),
        "pred_masks": masks,
        "gt_class_ids": np.array([6]),
        "gt_RTs": np.eye(4)[None],
        "gt_scales": np.ones((1, 3)),
        "gt_handle_visibility": np.array([0]),
    }
    (tmp_path / "det.pkl").write_bytes(pickle.dumps(data))
    det = nocs.read_detections(tmp_path / "det.pkl")
    assert det["pred_masks"].shape == (2, 6, 8) and det["pred_masks"].dtype == bool
    assert det["pred_masks"][0].sum() == 4 and det["gt_handle_visibility"].tolist() == [0]
    data["pred_masks"] = masks[..., :1]
    (tmp_path / "bad_det.pkl").write_bytes(pickle.dumps(data))
    with pytest.raises(ValueError, match="bad_det.pkl.*pred_masks"):
        nocs.read_detections(tmp_path / "bad_det.pkl")


def test_mug_handle_lookup(tmp_path):
    table = {"scene_1": np.arange(3), "scene_1_res": np.array([0.0, 1.0, 1.0])}
    (tmp_path / "mug_handle.pkl").write_bytes(pickle.dumps(table))
    loaded = nocs.read_mug_handle(tmp_path / "mug_handle.pkl")
    assert nocs.mug_handle_lookup(loaded, "scene_1", "0001") == 1
    assert nocs.mug_handle_lookup(loaded, "scene_1", "0000") == 0
    assert nocs.mug_handle_lookup(loaded, "scene_2", "0000") is None


@pytest.mark.parametrize(
    "reader, what",
    [(nocs.read_model_points, "model-point pickle"), (nocs.read_mug_meta, "mug meta pickle"),
     (nocs.read_mug_handle, "mug handle pickle")],
)
def test_table_pickles_must_hold_a_dict(tmp_path, reader, what):
    path = tmp_path / "table.pkl"
    path.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(ValueError, match=f"table.pkl: {what} must hold a dict, got list"):
        reader(path)


def test_write_label_round_trips_through_read_label(tmp_path):
    rotation = np.eye(3)[[1, 0, 2]] * [1, 1, -1]
    rows = [nocs.TruthRow(6, 2, "mug_a_norm", np.array([1, 2, 30, 40]), 0.21, rotation, np.array([0.1, 0.0, 0.7]),
                          0, 300, np.array([0.6, 0.5, 0.6])),
            nocs.TruthRow(1, 5, "bottle_a_norm", np.array([5, 6, 50, 60]), 0.3, np.eye(3), np.zeros(3), 1, 80,
                          np.array([0.3, 0.9, 0.3]))]
    for test_split in (False, True):
        path = tmp_path / f"{test_split}_label.pkl"
        nocs.write_label(path, rows, test_split)
        label = nocs.read_label(path)
        assert set(nocs.LABEL_KEYS) <= set(label)
        assert label["class_ids"].tolist() == [6, 1] and label["instance_ids"].tolist() == [2, 5]
        assert label["model_list"] == ["mug_a_norm", "bottle_a_norm"]
        np.testing.assert_array_equal(label["bboxes"], [[1, 2, 30, 40], [5, 6, 50, 60]])
        np.testing.assert_allclose(label["rotations"][0], rotation)
        assert label["handle_visibility"].tolist() == [0, 1] and label["depth_pixels"].tolist() == [300, 80]
        assert ("poses" in label) == ("size" in label) == test_split
    np.testing.assert_allclose(label["poses"][0][:3, :3], 0.21 * rotation, atol=1e-7)
    np.testing.assert_allclose(label["poses"][0][:3, 3], [0.1, 0.0, 0.7], atol=1e-7)
    with pytest.raises(ValueError, match="size"):
        nocs.write_label(tmp_path / "x_label.pkl", [rows[0]._replace(size=None)], True)
