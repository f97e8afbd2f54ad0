"""Every data reader refuses a pickle that names code, names the file and the global, runs nothing."""

import logging
import pickle
import shutil

import numpy as np
import pytest
from hostile_files import PAYLOAD_NAMES, python2_pickle, refused_global, write_hostile_pickle

from hspose.data import nocs
from hspose.data.datasets import PoseDataset
from hspose.detect import from_pickle
from hspose.evaluation.results import load_frame_results
from hspose.safe_pickle import UnsafePickleError

LABEL = {"class_ids": [1], "instance_ids": [1], "model_list": ["bottle_a_norm"], "bboxes": np.zeros((1, 4), np.int64),
         "scales": np.ones(1, np.float32), "rotations": np.eye(3, dtype=np.float32)[None],
         "translations": np.zeros((1, 3), np.float32)}
READERS = {
    "label": (nocs.read_label, LABEL),
    "model points": (nocs.read_model_points, {"bottle_a_norm": np.zeros((4, 3))}),
    "mug meta": (nocs.read_mug_meta, {"mug_a_norm": [np.zeros(3), 1.0]}),
    "ground truth": (nocs.read_gt_pickle, {"gt_RTs": np.eye(4)[None]}),
    "detections": (nocs.read_detections, {"pred_class_ids": np.array([1]), "pred_bboxes": np.zeros((1, 4)),
                                          "pred_scores": np.ones(1), "pred_masks": np.ones((4, 5, 1), bool)}),
    "mug handle": (nocs.read_mug_handle, {"scene_1_res": np.array([1.0])}),
    "detector pickle": (from_pickle, {"pred_class_ids": np.array([1]), "pred_bboxes": np.zeros((1, 4)),
                                      "pred_scores": np.ones(1), "pred_masks": np.ones((4, 5, 1), bool)}),
}


@pytest.mark.parametrize("payload", PAYLOAD_NAMES)
@pytest.mark.parametrize("reader", sorted(READERS))
def test_every_nocs_reader_refuses_code(tmp_path, reader, payload):
    read, plausible = READERS[reader]
    marker = tmp_path / "ran"
    path = write_hostile_pickle(tmp_path / "file.pkl", marker, payload, around=plausible, protocol=2)
    with pytest.raises(UnsafePickleError) as caught:
        read(path)
    assert str(path) in str(caught.value) and refused_global(marker, payload) in str(caught.value)
    assert not marker.exists()
    # the same content without the payload reads: the refusal is the payload's, not the reader's
    path.write_bytes(pickle.dumps(plausible, protocol=2))
    read(path)


@pytest.mark.parametrize("reader", sorted(READERS))
def test_python2_latin1_pickles_still_load(tmp_path, reader):
    read, plausible = READERS[reader]
    path = tmp_path / "py2.pkl"
    path.write_bytes(python2_pickle(plausible))
    assert b"cnumpy.core.multiarray\n_reconstruct" in path.read_bytes()
    expected = read(tmp_path / "py2.pkl")
    path.write_bytes(pickle.dumps(plausible, protocol=pickle.HIGHEST_PROTOCOL))
    fresh = read(path)
    if isinstance(expected, dict):
        assert expected.keys() == fresh.keys()
        for key in expected:
            a, b = expected[key], fresh[key]
            if isinstance(a, np.ndarray):
                assert a.dtype == b.dtype and np.array_equal(a, b), key
            elif isinstance(a, tuple):
                assert all(np.array_equal(x, y) for x, y in zip(a, b)), key
            else:
                assert a == b, key
    else:  # Detections
        assert np.array_equal(expected.masks, fresh.masks) and list(expected.categories) == list(fresh.categories)


@pytest.mark.parametrize("payload", PAYLOAD_NAMES)
def test_result_pickles_refuse_code(tmp_path, payload):
    marker = tmp_path / "ran"
    folder = tmp_path / "results"
    folder.mkdir()
    path = write_hostile_pickle(folder / "results_0000.pkl", marker, payload, around={"gt_class_ids": [1]})
    with pytest.raises(UnsafePickleError) as caught:
        load_frame_results(folder)
    assert str(path) in str(caught.value) and refused_global(marker, payload) in str(caught.value)
    assert not marker.exists()


def test_a_refused_label_skips_its_frame_and_is_counted(prepared_tree, tmp_path, caplog):
    root = tmp_path / "t"
    shutil.copytree(prepared_tree[0], root, ignore=shutil.ignore_patterns(".hspose_index"))
    clean = PoseDataset(root, "Real", "train", index_cache=False)
    marker = tmp_path / "ran"
    path = root / "Real" / "train" / "scene_1" / "0001_label.pkl"
    label = pickle.loads(path.read_bytes())
    instances = len(label["class_ids"])
    write_hostile_pickle(path, marker, "exec", around=label)
    with caplog.at_level(logging.WARNING, logger="hspose"):
        dataset = PoseDataset(root, "Real", "train")
    assert len(dataset) == len(clean) - instances
    refused = [row for row in dataset.excluded if row[1] == -1]
    assert [row[0] for row in refused] == ["train/scene_1/0001"] and "builtins.exec" in refused[0][2]
    assert "1 of" in caplog.text and str(path) in caplog.text
    # the cached index remembers the refusal; nothing ran either time
    again = PoseDataset(root, "Real", "train")
    assert [row for row in again.excluded if row[1] == -1] == refused
    assert not marker.exists()


def test_a_dataset_of_refused_labels_is_an_error_naming_one(prepared_tree, tmp_path):
    root = tmp_path / "t"
    shutil.copytree(prepared_tree[0], root, ignore=shutil.ignore_patterns(".hspose_index"))
    marker = tmp_path / "ran"
    for path in (root / "Real" / "train").rglob("*_label.pkl"):
        write_hostile_pickle(path, marker, "os.system", around=pickle.loads(path.read_bytes()))
    with pytest.raises(ValueError, match=r"no usable instance.*frames refused.*_label\.pkl.*refused to unpickle"):
        PoseDataset(root, "Real", "train")
    assert not marker.exists()


def test_prepare_drops_a_frame_whose_ground_truth_names_code(raw_tree, tmp_path):
    from hspose.data.prepare import prepare

    root = tmp_path / "raw"
    shutil.copytree(raw_tree[0], root)
    marker = tmp_path / "ran"
    gt = sorted((root / "gts" / "real_test").glob("*.pkl"))[0]
    write_hostile_pickle(gt, marker, "subprocess.Popen", around=pickle.loads(gt.read_bytes()))
    manifest = prepare(root, progress=False)
    reasons = {d["frame"]: d["reason"] for d in manifest["frames_dropped"]}
    hit = [reason for reason in reasons.values() if "subprocess.Popen" in reason]
    assert len(hit) == 1 and str(gt) in hit[0]
    assert not marker.exists()
