import json
import shutil

import numpy as np
import pytest

from hspose.cli import main as cli_main
from hspose.data.nocs import read_label, read_list, read_model_points, read_mug_meta
from hspose.data.prepare import prepare


def rotation_error_deg(a, b):
    return np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1)))


def test_labels_reproduce_truth_with_spd_keys_and_units(prepared_tree):
    root, truth, manifest = prepared_tree
    assert manifest["frames_dropped"] == [] and manifest["instances_dropped"] == []
    mug_meta = read_mug_meta(root / "obj_models" / "mug_meta.pkl")
    for rel, objects in truth.items():
        source = "CAMERA" if rel.startswith("train/0") else "Real"
        label = read_label(root / source / f"{rel}_label.pkl")
        raw = __import__("pickle").loads((root / source / f"{rel}_label.pkl").read_bytes())
        assert raw["bboxes"].dtype == np.int32 and raw["scales"].dtype == np.float32
        assert raw["rotations"].dtype == np.float32 and isinstance(raw["model_list"], list)
        assert sorted(label["instance_ids"].tolist()) == sorted(
            o[0] for o in objects
        )  # distractor (class 0) out
        for inst, model, s, R, T in objects:
            i = label["instance_ids"].tolist().index(inst)
            assert label["model_list"][i] == model.name and label["class_ids"][i] == model.class_id
            if model.class_id == 6:
                shift, scale = mug_meta[model.name]
                T, s = T - s * R @ shift, s / scale  # re-centred mug frame
            assert rotation_error_deg(label["rotations"][i], R) < 1.0
            # Real train: PnP refined with depth; test: the GT pickles; CAMERA: RANSAC on depth.
            tolerance = 0.002
            assert np.linalg.norm(label["translations"][i] - T) < tolerance
            assert abs(label["scales"][i] / s - 1) < 0.01
        if rel.startswith("test"):
            assert raw["poses"].shape == (len(objects), 4, 4) and raw["size"].dtype == np.float64
            pose = raw["poses"][0]
            assert np.allclose(pose[:3, :3], raw["scales"][0] * raw["rotations"][0], atol=1e-5)
    train = read_label(root / "Real" / "train" / "scene_1" / "0000_label.pkl")
    hidden = read_label(root / "Real" / "train" / "scene_1" / "0001_label.pkl")
    assert train["handle_visibility"][train["class_ids"].tolist().index(6)] == 1
    assert hidden["handle_visibility"][hidden["class_ids"].tolist().index(6)] == 0


def test_model_pickles_nocs_units_and_mug_meta(prepared_tree):
    root = prepared_tree[0]
    models = read_model_points(root / "obj_models" / "real_train.pkl")
    assert set(models) == {"bottle_a_norm", "camera_a_norm", "mug_a_norm"}
    for name, points in models.items():
        assert points.shape == (1024, 3)
        if name != "mug_a_norm":
            assert abs(np.linalg.norm(np.ptp(points, axis=0)) - 1) < 0.02  # unit diagonal
    mug = models["mug_a_norm"]
    assert abs(np.linalg.norm(2 * np.abs(mug).max(0)) - 1) < 1e-6
    shift, scale = read_mug_meta(root / "obj_models" / "mug_meta.pkl")["mug_a_norm"]
    # By hand: the mug's tight box spans x -0.05..0.05, y -0.05..0.05, z -0.04..0.04 m (NOCS = metric
    # / its diagonal ‖(0.1, 0.1, 0.08)‖). The body (x -0.05..0.03, diameter the z extent 0.08) has its
    # axis at x = -0.01 m, so the shift is +0.01 m along x; after it the box reaches (0.06, 0.05,
    # 0.04) m from the axis, so scale = ‖(0.1, 0.1, 0.08)‖ / ‖2 · (0.06, 0.05, 0.04)‖.
    diagonal = np.linalg.norm([0.1, 0.1, 0.08])
    assert abs(shift[0] * diagonal - 0.01) < 0.001  # within 1 mm
    assert shift[1] == 0 and shift[2] == 0
    assert scale == pytest.approx(diagonal / np.linalg.norm([0.12, 0.10, 0.08]), rel=1e-4)
    camera = read_model_points(root / "obj_models" / "camera_train.pkl")
    assert list(camera) == ["0123abcd"]


def test_lists_and_manifest(prepared_tree):
    root = prepared_tree[0]
    assert read_list(root / "Real" / "train_list.txt") == ["train/scene_1/0000", "train/scene_1/0001"]
    assert read_list(root / "Real" / "test_list_all.txt") == ["test/scene_1/0000"]
    assert read_list(root / "CAMERA" / "train_list.txt") == ["train/00000/0000"]
    manifest = json.loads((root / "prepare_manifest.json").read_text())
    assert manifest["splits"]["Real/train"] == {"frames": 2, "kept": 2}


def test_bad_frames_are_recorded_and_prepare_goes_on(raw_tree, tmp_path):
    root = tmp_path / "t"
    shutil.copytree(raw_tree[0], root)
    scene = root / "Real" / "train" / "scene_1"
    data = (scene / "0000_mask.png").read_bytes()
    (scene / "0000_mask.png").write_bytes(data[: len(data) // 3])  # truncated PNG
    (scene / "0001_meta.txt").write_text("2 6 mug_a_norm\n")  # instance 3 unknown to meta
    (root / "Real" / "test" / "scene_1" / "0000_depth.png").write_bytes(b"")  # empty / corrupt
    manifest = prepare(root, progress=False, workers=2)
    dropped = {d["frame"]: d["reason"] for d in manifest["frames_dropped"]}
    assert "0000_mask.png" in dropped["Real/train/scene_1/0000"]
    assert "0000_depth.png" in dropped["Real/test/scene_1/0000"]
    unknown = [d for d in manifest["instances_dropped"] if d["frame"] == "Real/train/scene_1/0001"]
    assert unknown == [
        {"frame": "Real/train/scene_1/0001", "instance_id": 3, "reason": "mask id not in meta.txt"}
    ]
    assert read_list(root / "Real" / "train_list.txt") == ["train/scene_1/0001"]
    assert read_list(root / "CAMERA" / "train_list.txt") == ["train/00000/0000"]
    # Resume: a second run redoes nothing that is done (the journal), and the fixed frame is redone.
    (scene / "0000_mask.png").write_bytes((raw_tree[0] / "Real/train/scene_1/0000_mask.png").read_bytes())
    journal = root / ".hspose_prepare" / "shard-0-of-1.jsonl"
    lines = journal.read_text().splitlines()
    keep = [line for line in lines if json.loads(line)["frame"] != "train/scene_1/0000"]
    journal.write_text("\n".join(keep) + "\n")
    label_0001 = (scene / "0001_label.pkl").stat().st_mtime_ns
    manifest = prepare(root, progress=False)
    assert [d["frame"] for d in manifest["frames_dropped"]] == ["Real/test/scene_1/0000"]
    assert read_list(root / "Real" / "train_list.txt") == ["train/scene_1/0000", "train/scene_1/0001"]
    assert (scene / "0001_label.pkl").stat().st_mtime_ns == label_0001


def test_shards_merge_to_the_single_run(raw_tree, prepared_tree, tmp_path):
    root = tmp_path / "t"
    shutil.copytree(raw_tree[0], root)
    for i in range(2):
        assert prepare(root, shard=(i, 2), progress=False)["mode"] == "shard"
    manifest = prepare(root, merge=True, progress=False)
    assert manifest["splits"] == prepared_tree[2]["splits"]
    for rel in ("Real/train/scene_1/0000", "CAMERA/train/00000/0000"):
        a, b = read_label(root / f"{rel}_label.pkl"), read_label(prepared_tree[0] / f"{rel}_label.pkl")
        assert np.array_equal(a["rotations"], b["rotations"])  # seeded: bit-identical across shardings


def test_preprocessed_tree_is_only_validated(prepared_tree, tmp_path, capsys):
    root = tmp_path / "t"
    shutil.copytree(prepared_tree[0], root, ignore=shutil.ignore_patterns("*_coord.png", ".hspose_prepare"))
    assert cli_main(["prepare", "--root", str(root), "--no-progress"]) == 0
    assert "0 problem" in capsys.readouterr().out
    (root / "Real" / "train" / "scene_1" / "0001_label.pkl").write_bytes(b"junk")
    assert cli_main(["prepare", "--root", str(root), "--no-progress"]) == 1
    assert "0001_label.pkl" in capsys.readouterr().out


def test_wrong_root(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a NOCS root"):
        prepare(tmp_path, progress=False)
    assert cli_main(["prepare", "--root", str(tmp_path / "missing")]) == 2


def _labels(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*_label.pkl"))}


def _listed_frames_are_whole(root):
    for source, split in (("Real", "train"), ("Real", "test"), ("CAMERA", "train")):
        listed = root / source / f"{split}_list.txt"
        for rel in read_list(listed):
            read_label(root / source / f"{rel}_label.pkl")  # loads
            assert (root / source / f"{rel}_depth.png").is_file() and (root / source / f"{rel}_mask.png").is_file()


def test_rerun_rechecks_done_frames_and_redoes_broken_or_restored_ones(raw_tree, tmp_path, caplog):
    root = tmp_path / "t"
    shutil.copytree(raw_tree[0], root)
    first = prepare(root, progress=False)
    assert first["frames_dropped"] == [] and first["frames_redone"] == []
    good = _labels(root)
    # Nothing changed: nothing is redone, and no label is rewritten.
    stamps = {p: p.stat().st_mtime_ns for p in root.rglob("*_label.pkl")}
    assert prepare(root, progress=False)["frames_redone"] == []
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*_label.pkl")} == stamps

    scene = root / "Real" / "train" / "scene_1"
    depth = (scene / "0000_depth.png").read_bytes()
    (scene / "0000_depth.png").unlink()
    (root / "Real" / "test" / "scene_1" / "0000_meta.txt").write_text("1 one bottle\n")  # corrupt
    label = root / "CAMERA" / "train" / "00000" / "0000_label.pkl"
    label.write_bytes(label.read_bytes()[:40])  # truncated
    with caplog.at_level("WARNING", logger="hspose"):
        manifest = prepare(root, progress=False, workers=2)  # the re-checks run in the pool too
    redone = {r["frame"]: r["reason"] for r in manifest["frames_redone"]}
    assert set(redone) == {"Real/train/scene_1/0000", "Real/test/scene_1/0000", "CAMERA/train/00000/0000"}
    assert "0000_depth.png missing" in redone["Real/train/scene_1/0000"]
    assert "0000_meta.txt changed" in redone["Real/test/scene_1/0000"]
    assert "0000_label.pkl changed" in redone["CAMERA/train/00000/0000"]
    assert all(frame in caplog.text for frame in ("scene_1/0000", "00000/0000"))
    dropped = {d["frame"]: d["reason"] for d in manifest["frames_dropped"]}
    assert set(dropped) == {"Real/train/scene_1/0000", "Real/test/scene_1/0000"}
    assert "0000_depth.png" in dropped["Real/train/scene_1/0000"]
    assert "0000_meta.txt" in dropped["Real/test/scene_1/0000"]
    assert _labels(root)["CAMERA/train/00000/0000_label.pkl"] == good["CAMERA/train/00000/0000_label.pkl"]
    assert read_list(root / "Real" / "train_list.txt") == ["train/scene_1/0001"]
    assert read_list(root / "Real" / "test_list.txt") == []
    _listed_frames_are_whole(root)

    # The depth comes back (and the meta is repaired): both frames are redone and listed again.
    (scene / "0000_depth.png").write_bytes(depth)
    shutil.copy(raw_tree[0] / "Real" / "test" / "scene_1" / "0000_meta.txt", root / "Real" / "test" / "scene_1")
    manifest = prepare(root, progress=False)
    redone = {r["frame"]: r["reason"] for r in manifest["frames_redone"]}
    assert set(redone) == {"Real/train/scene_1/0000", "Real/test/scene_1/0000"}
    assert "0000_depth.png restored" in redone["Real/train/scene_1/0000"]
    assert manifest["frames_dropped"] == [] and _labels(root) == good
    _listed_frames_are_whole(root)


def test_a_label_that_no_longer_loads_is_redone_even_with_its_stamp(raw_tree, tmp_path):
    root = tmp_path / "t"
    shutil.copytree(raw_tree[0], root)
    prepare(root, progress=False)
    label = root / "Real" / "train" / "scene_1" / "0001_label.pkl"
    good, stat = label.read_bytes(), label.stat()
    label.write_bytes(b"\0" * len(good))  # same size ...
    import os

    os.utime(label, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # ... and time: only loading tells
    manifest = prepare(root, progress=False)
    assert [r["frame"] for r in manifest["frames_redone"]] == ["Real/train/scene_1/0001"]
    assert "corrupt label pickle" in manifest["frames_redone"][0]["reason"]
    assert label.read_bytes() == good


def test_redo_prepares_everything_again(raw_tree, tmp_path, capsys):
    root = tmp_path / "t"
    shutil.copytree(raw_tree[0], root)
    prepare(root, progress=False)
    good = _labels(root)
    stamps = {p: p.stat().st_mtime_ns for p in [*root.rglob("*_label.pkl"), *root.glob("obj_models/*.pkl")]}
    assert cli_main(["prepare", "--root", str(root), "--redo", "--no-progress"]) == 0
    assert "frames kept" in capsys.readouterr().out
    assert all(p.stat().st_mtime_ns != t for p, t in stamps.items())  # every label and model pickle rewritten
    assert _labels(root) == good
    journal = (root / ".hspose_prepare" / "shard-0-of-1.jsonl").read_text().splitlines()
    assert len(journal) == sum(1 for _ in root.rglob("*_meta.txt"))  # the old journal was replaced


def test_gt_pickles_are_found_once_under_each_naming(tmp_path):
    from hspose.data.prepare_frames import FrameContext, PrepareConfig, gt_candidates

    camera, real = tmp_path / "gts" / "val", tmp_path / "gts" / "real_test"
    camera.mkdir(parents=True)
    real.mkdir(parents=True)
    names = ["results_val_00000_0000.pkl", "results_test_scene_1_0000.pkl", "results_real_test_scene_1_0000.pkl"]
    for folder, name in zip((camera, real, real), names):
        (folder / name).write_bytes(b"")
    context = FrameContext(root=tmp_path, config=PrepareConfig(), intrinsics={}, models={}, mug_meta={},
                           gt_dirs={("CAMERA", "val"): [camera], ("Real", "test"): [real]}, mug_handle=None)
    # CAMERA val: SPD's and NOCS's names coincide; the file is listed (and so read) once.
    assert gt_candidates(context, "CAMERA", "val", "val/00000/0000") == [camera / names[0]]
    assert gt_candidates(context, "Real", "test", "test/scene_1/0000") == [real / names[1], real / names[2]]


def test_every_layout_table_names_every_split():
    from hspose.data.layout import LIST_FILES, MODEL_PICKLES, NOCS_SUBSETS, SPLITS, TEST_SPLITS

    # prepare indexes each table by (source, split) of SPLITS; a split missing from one is a KeyError there
    assert set(MODEL_PICKLES) == set(LIST_FILES) == set(NOCS_SUBSETS) == set(SPLITS)
    assert set(TEST_SPLITS) < {split for _, split in SPLITS}
