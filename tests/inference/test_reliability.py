"""The table of docs/reliability.md, one test per row: bad inputs and faults of predict, evaluate-results
and export, and what each gets (a one-line error with exit code 2, a reported skip, or a partial run)."""

import errno
import json
import logging
import os
import sys

import numpy as np
import pytest
from inference_helpers import CATEGORIES, write_frame_files
from PIL import Image

from hspose.cli import main
from hspose.data.images import load_depth, load_depth_input
from hspose.inference import PoseEstimator


@pytest.fixture(scope="module")
def frame(tmp_path_factory, scene):
    return write_frame_files(tmp_path_factory.mktemp("reliability"), scene)


def predict(frame, *extra, depth=None, checkpoint=None):
    folder, ckpt, _ = frame
    return main(["predict", "--depth", str(depth or folder / "depth.png"), "--intrinsics", "real275", "--masks",
                 str(folder / "mask.png"), "--categories", *CATEGORIES, "--checkpoint", str(checkpoint or ckpt),
                 *extra])


def last_error(caplog):
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert errors, "no error was logged"
    assert "\n" not in errors[-1] and "Traceback" not in errors[-1]
    return errors[-1]


# --- outputs: checked before the work starts -------------------------------------------------------------

def test_out_onto_an_existing_directory_fails_before_any_work(frame, tmp_path, caplog):
    # a missing checkpoint would fail later: the output check comes first
    assert predict(frame, "--out", str(tmp_path), checkpoint=tmp_path / "missing.pt") == 2
    assert f"--out {tmp_path}: is an existing directory" in last_error(caplog)


def test_out_under_a_file_fails_before_any_work(frame, tmp_path, caplog):
    (tmp_path / "file").write_text("x")
    assert predict(frame, "--out", str(tmp_path / "file" / "p.json"), checkpoint=tmp_path / "missing.pt") == 2
    assert "is a file, not a directory" in last_error(caplog)


def test_viz_onto_an_existing_directory_fails_before_any_work(frame, tmp_path, caplog):
    assert predict(frame, "--out", str(tmp_path / "p.json"), "--viz", str(tmp_path),
                   checkpoint=tmp_path / "missing.pt") == 2
    assert f"--viz {tmp_path}: is an existing directory" in last_error(caplog)


def test_out_in_an_unwritable_folder_fails_before_any_work(frame, tmp_path, caplog, monkeypatch):
    import hspose.cli._outputs as outputs

    def refuse(*args, dir=None, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", str(dir))

    monkeypatch.setattr(outputs.tempfile, "mkstemp", refuse)  # as a read-only folder answers a non-root user
    assert predict(frame, "--out", str(tmp_path / "p.json"), checkpoint=tmp_path / "missing.pt") == 2
    assert f"--out {tmp_path / 'p.json'}: cannot write in {tmp_path} (Permission denied)" in last_error(caplog)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_out_in_a_read_only_folder(frame, tmp_path, caplog):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        assert predict(frame, "--out", str(locked / "p.json"), checkpoint=tmp_path / "missing.pt") == 2
        assert "cannot write in" in last_error(caplog)
    finally:
        locked.chmod(0o755)


def test_evaluate_results_out_onto_a_file_fails_before_scoring(tmp_path, caplog):
    results = tmp_path / "results"
    results.mkdir()
    (tmp_path / "report").write_text("x")
    assert main(["evaluate-results", str(results), "--out", str(tmp_path / "report")]) == 2
    assert f"--out {tmp_path / 'report'}: is an existing file, expected a folder" in last_error(caplog)


def test_export_out_onto_a_directory_fails_before_tracing(tmp_path, caplog):
    assert main(["export", "--checkpoint", str(tmp_path / "missing.pt"), "--out", str(tmp_path)]) == 2
    assert f"--out {tmp_path}: is an existing directory" in last_error(caplog)


def test_export_without_onnxruntime_gives_the_install_hint(frame, tmp_path, caplog, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails as if not installed
    assert main(["export", "--checkpoint", str(frame[1]), "--out", str(tmp_path / "m.onnx")]) == 2
    message = last_error(caplog)
    assert "onnxruntime, which is not installed" in message and "pip install 'hspose[export]'" in message


def test_full_disk_keeps_the_previous_result_and_names_the_path(frame, tmp_path, caplog, monkeypatch):
    import hspose.fileio

    out = tmp_path / "p.json"
    assert predict(frame, "--out", str(out)) == 0
    good = out.read_bytes()

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device", str(out))

    monkeypatch.setattr(hspose.fileio.os, "fsync", full)
    assert predict(frame, "--out", str(out)) == 2
    assert last_error(caplog) == f"{out}: No space left on device"
    assert out.read_bytes() == good and json.loads(good)["objects"]  # the good file is intact
    assert [p.name for p in tmp_path.iterdir()] == ["p.json"]  # no temporary left behind


def test_any_oserror_is_one_line_naming_the_path(frame, tmp_path, caplog):
    unreadable = tmp_path / "depth.png"
    unreadable.mkdir()  # a directory where a file is expected
    assert predict(frame, "--out", str(tmp_path / "p.json"), depth=unreadable) == 2
    assert str(unreadable) in last_error(caplog)


# --- the skip rule and bad depth ----------------------------------------------------------------------------

def test_small_masks_are_skipped_by_their_depth_pixels(frame, scene):
    estimator = PoseEstimator.from_model(frame[2])
    masks = scene["masks"].copy()
    ys, xs = np.nonzero(masks[1])
    masks[1] = False
    masks[1][ys[:30], xs[:30]] = True  # 30 pixels: the crop upsampling turns them into hundreds of points
    poses = estimator.estimate(scene["depth"], scene["K"], masks, CATEGORIES)
    assert poses.indices == [0, 2, 3, 4]
    assert poses.skipped[0].reason == ("too few points with depth: 30 of the mask's 30 pixels have valid depth, "
                                       "need at least 50")
    masks[1][ys[:50], xs[:50]] = True  # 50 pixels: enough
    assert estimator.estimate(scene["depth"], scene["K"], masks, CATEGORIES).indices == [0, 1, 2, 3, 4]


def test_saturated_and_out_of_range_depth_is_dropped_and_counted(frame, scene):
    estimator = PoseEstimator.from_model(frame[2])
    depth = scene["depth"].copy()
    ys, xs = np.nonzero(scene["masks"][0])
    depth[ys[:40], xs[:40]] = 65535          # saturated
    depth[ys[40:50], xs[40:50]] = 12000      # 12 m: beyond the 10 m range
    poses = estimator.estimate(depth, scene["K"], scene["masks"], CATEGORIES)
    assert poses.warnings == ["object 0 (bottle): 40 saturated and 10 out-of-range (> 10 m) depth pixels dropped "
                              "inside its mask"]
    cleared = scene["depth"].copy()
    cleared[ys[:50], xs[:50]] = 0            # the same pixels as missing depth: the same poses
    reference = estimator.estimate(cleared, scene["K"], scene["masks"], CATEGORIES)
    for a, b in zip(poses, reference):
        np.testing.assert_array_equal(a.translation, b.translation)
    # all of a mask saturated: skipped, with the count
    depth = scene["depth"].copy()
    depth[scene["masks"][3]] = 65535
    poses = estimator.estimate(depth, scene["K"], scene["masks"], CATEGORIES)
    skip = poses.skipped[0]
    assert skip.index == 3 and skip.reason.endswith(f"({int(scene['masks'][3].sum())} saturated depth pixels dropped)")


def test_saturated_depth_warning_reaches_the_json(frame, scene, tmp_path):
    depth = scene["depth"].copy()
    depth[scene["masks"][4] & (np.arange(640)[None] % 2 == 0)] = 65535
    Image.fromarray(depth).save(tmp_path / "d.png")
    assert predict(frame, "--out", str(tmp_path / "p.json"), depth=tmp_path / "d.png") == 0
    (warning,) = json.loads((tmp_path / "p.json").read_text())["warnings"]
    assert warning.startswith("object 4 (mug): ") and "saturated depth pixels dropped" in warning


@pytest.mark.parametrize("kind", ["colour photo", "grey mask as RGB", "8-bit mask"])
def test_non_depth_images_are_refused_with_a_hint(frame, tmp_path, caplog, kind):
    rng = np.random.default_rng(0)
    if kind == "colour photo":
        image = rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
    elif kind == "grey mask as RGB":
        image = np.repeat(np.asarray(Image.open(frame[0] / "mask.png"))[:, :, None], 3, axis=2)
    else:
        image = np.asarray(Image.open(frame[0] / "mask.png"))
    Image.fromarray(image).save(tmp_path / "x.png")
    assert predict(frame, "--out", str(tmp_path / "p.json"), depth=tmp_path / "x.png") == 2
    message = last_error(caplog)
    assert "not a depth image" in message and "--depth needs a single-channel 16-bit PNG" in message
    assert not (tmp_path / "p.json").exists()


def test_camera_encoded_depth_is_still_read(tmp_path, scene):
    depth = scene["depth"]
    encoded = np.zeros((*depth.shape, 3), np.uint8)
    encoded[:, :, 0], encoded[:, :, 1] = depth % 256, depth // 256  # R low byte, G high byte
    encoded[depth == 0, 0], encoded[depth == 0, 1] = 32001 % 256, 32001 // 256
    Image.fromarray(encoded).save(tmp_path / "c.png")
    np.testing.assert_array_equal(load_depth_input(tmp_path / "c.png"), depth)
    np.testing.assert_array_equal(load_depth(tmp_path / "c.png"), depth)  # the dataset reader


# --- directory mode: one bad frame ---------------------------------------------------------------------------

def test_depth_dir_reports_bad_frames_and_writes_the_rest(frame, tmp_path, caplog):
    folder = frame[0]
    depth_dir, mask_dir = tmp_path / "depth", tmp_path / "masks"
    depth_dir.mkdir()
    mask_dir.mkdir()
    for name in ("a", "b", "c"):
        (depth_dir / f"{name}.png").write_bytes((folder / "depth.png").read_bytes())
        (mask_dir / f"{name}.png").write_bytes((folder / "mask.png").read_bytes())
    Image.fromarray(np.zeros((480, 640), np.uint16)).save(depth_dir / "b.png")  # all-zero depth
    out = tmp_path / "all.json"
    assert main(["predict", "--depth-dir", str(depth_dir), "--intrinsics", "real275", "--masks", str(mask_dir),
                 "--categories", *CATEGORIES, "--checkpoint", str(frame[1]), "--out", str(out)]) == 1
    data = json.loads(out.read_text())
    assert [f["frame"] for f in data["frames"]] == ["a", "c"]
    (failed,) = data["failed"]
    assert failed["frame"] == "b" and str(depth_dir / "b.png") in failed["error"]
    assert "no valid pixel" in failed["error"]
    assert any(str(depth_dir / "b.png") in m for m in
               [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR])


# --- messages ---------------------------------------------------------------------------------------------------

def test_intrinsics_with_a_non_number_names_the_file_and_key(frame, tmp_path, caplog):
    bad = tmp_path / "K.json"
    bad.write_text(json.dumps({"fx": "abc", "fy": 590.0, "cx": 320.0, "cy": 240.0}))
    folder, checkpoint, _ = frame
    assert main(["predict", "--depth", str(folder / "depth.png"), "--intrinsics", str(bad), "--masks",
                 str(folder / "mask.png"), "--categories", *CATEGORIES, "--checkpoint", str(checkpoint),
                 "--out", str(tmp_path / "p.json")]) == 2
    assert last_error(caplog) == f"{bad}: key 'fx' must be a number, got 'abc'"


def test_maskrcnn_without_torchvision_gives_the_install_hint(frame, tmp_path, caplog, monkeypatch):
    monkeypatch.setitem(sys.modules, "torchvision", None)
    folder, checkpoint, _ = frame
    Image.fromarray(np.zeros((480, 640, 3), np.uint8)).save(tmp_path / "c.png")
    assert main(["predict", "--depth", str(folder / "depth.png"), "--color", str(tmp_path / "c.png"),
                 "--intrinsics", "real275", "--detector", "maskrcnn-coco", "--checkpoint", str(checkpoint),
                 "--out", str(tmp_path / "p.json")]) == 2
    assert "pip install 'hspose[detect]'" in last_error(caplog)
