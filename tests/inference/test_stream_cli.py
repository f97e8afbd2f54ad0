"""predict with a detector: one frame, a --stream folder (with --track and a bad frame), and --realsense
against a fake pyrealsense2 that replays the same frames through the same code path."""

import json
import sys
import types

import numpy as np
import pytest
from inference_helpers import OBJECTS, render_boxes, rotation_about, saved_small_model
from PIL import Image

from hspose.cli import main
from hspose.geometry.camera import REAL275

# The stub detector segments by exact colour: each object is painted in its own colour.
PALETTE = [(200, 30, 30), (30, 200, 30), (30, 30, 200), (200, 200, 30), (200, 30, 200)]
SCORES = [0.9, 0.8, 0.3, 0.7, 0.6]
STUB = f"""
import numpy as np
from hspose.detect import Detections

PALETTE = {PALETTE!r}
CATEGORIES = {[o[0] for o in OBJECTS]!r}
SCORES = {SCORES!r}

def detect(color):
    masks = np.stack([(color == np.array(c, np.uint8)).all(axis=2) for c in PALETTE])
    present = masks.reshape(len(masks), -1).any(axis=1)
    return Detections(masks[present], [c for c, p in zip(CATEGORIES, present) if p],
                      np.array(SCORES)[present])
"""


def moved_objects(step):
    """The test scene with every object shifted 2 mm and turned 0.5° per frame."""
    return [(c, r @ rotation_about([0, 1, 0], np.radians(0.5 * step)), (x + 0.002 * step, y, z), e)
            for c, r, (x, y, z), e in OBJECTS]


def paint(masks):
    color = np.full((*masks.shape[1:], 3), 90, np.uint8)
    for mask, c in zip(masks, PALETTE):
        color[mask] = c
    return color


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("stream")
    model, checkpoint = saved_small_model(root)
    (root / "stub_detector.py").write_text(STUB)
    frames = root / "frames"
    frames.mkdir()
    for step in range(4):
        depth, masks = render_boxes(moved_objects(step))
        Image.fromarray(depth).save(frames / f"{step}_depth.png")
        Image.fromarray(paint(masks)).save(frames / f"{step}_color.png")
    K = REAL275
    (frames / "intrinsics.json").write_text(json.dumps({"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy}))
    return root, checkpoint, frames


def test_single_frame_with_a_detector_scores_threshold_and_overlay(setup, tmp_path):
    root, checkpoint, frames = setup
    out, viz = tmp_path / "p.json", tmp_path / "v.png"
    assert main(["predict", "--depth", str(frames / "0_depth.png"), "--color", str(frames / "0_color.png"),
                 "--intrinsics", "real275", "--detector", f"{root / 'stub_detector.py'}:detect", "--min-score", "0.5",
                 "--checkpoint", str(checkpoint), "--out", str(out), "--viz", str(viz)]) == 0
    data = json.loads(out.read_text())
    # the camera (score 0.3) is below --min-score; the others keep their detector scores
    assert [o["category"] for o in data["objects"]] == ["bottle", "bowl", "can", "mug"]
    assert [o["score"] for o in data["objects"]] == [0.9, 0.8, 0.7, 0.6]
    assert [o["detection"] for o in data["objects"]] == [0, 1, 3, 4]
    image = np.asarray(Image.open(viz))
    _, masks = render_boxes(moved_objects(0))
    color = np.asarray(Image.open(frames / "0_color.png"))
    inside = masks[1]
    # the mask tint changes the bowl's pixels, the background far from every box stays as it was
    assert (image[inside] != color[inside]).any(axis=1).mean() > 0.9
    assert (image[:20, :20] == color[:20, :20]).all()
    # the camera was filtered out before the overlay: its pixels away from other boxes are untouched
    cam = masks[2].copy()
    cam[:, :] &= ~np.any([m for i, m in enumerate(masks) if i != 2], axis=0)
    assert (image[cam] == color[cam]).all(axis=1).mean() > 0.5


def run_stream(args, capsys):
    code = main(["predict", *args])
    captured = capsys.readouterr()
    return code, captured


def test_stream_writes_one_line_per_frame_tracks_and_survives_a_bad_frame(setup, tmp_path, capsys):
    root, checkpoint, frames = setup
    folder = tmp_path / "frames"
    folder.mkdir()
    for f in frames.iterdir():
        (folder / f.name).write_bytes(f.read_bytes())
    # a fifth frame with a corrupt depth PNG; natural order puts "10" after "3"
    (folder / "10_depth.png").write_bytes(b"not a png")
    (folder / "10_color.png").write_bytes((frames / "0_color.png").read_bytes())
    out = tmp_path / "lines.jsonl"
    code, captured = run_stream(["--stream", str(folder), "--detector", f"{root / 'stub_detector.py'}:detect",
                                 "--checkpoint", str(checkpoint), "--out", str(out), "--track",
                                 "--viz", str(tmp_path / "viz")], capsys)
    assert code == 1  # a bad frame is reported in the exit code, after the stream went on
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["frame"] for r in lines] == ["0", "1", "2", "3", "10"]
    assert "error" in lines[4] and "10_depth.png" in lines[4]["error"]
    for record in lines[:4]:
        assert len(record["objects"]) == 5 and set(record["timings_ms"]) >= {"detector", "preprocess", "network"}
        assert [o["track_id"] for o in record["objects"]] == [0, 1, 2, 3, 4]
    # the smoothed pose lies between the previous smoothed pose and the raw observation
    first, second = lines[0]["objects"][0], lines[1]["objects"][0]
    assert first["translation"] == first["raw"]["translation"]
    t_prev, t_raw, t_new = (np.array(v) for v in (first["translation"], second["raw"]["translation"],
                                                   second["translation"]))
    np.testing.assert_allclose(t_new, t_prev + 0.4 * (t_raw - t_prev), atol=1e-12)
    assert "frames/s" in captured.err and "1 bad" in captured.err
    assert sorted(p.name for p in (tmp_path / "viz").iterdir()) == ["0.png", "1.png", "2.png", "3.png"]
    # an existing stream output is never overwritten
    assert main(["predict", "--stream", str(folder), "--detector", f"{root / 'stub_detector.py'}:detect",
                 "--checkpoint", str(checkpoint), "--out", str(out)]) == 2


class FakeFrame:
    def __init__(self, data):
        self.data = data

    def __bool__(self):
        return self.data is not None

    def get_data(self):
        return self.data


class FakeFrameset:
    def __init__(self, color, depth):
        self.color, self.depth = color, depth

    def get_depth_frame(self):
        return FakeFrame(self.depth)

    def get_color_frame(self):
        return FakeFrame(self.color)


def fake_pyrealsense2(frames, metres_per_unit, intrinsics, log):
    """A pyrealsense2 stand-in: same names and calls, replaying ``frames`` [(color, depth) or Exception]."""
    rs = types.ModuleType("pyrealsense2")
    rs.stream = types.SimpleNamespace(depth="depth", color="color")
    rs.format = types.SimpleNamespace(z16="z16", rgb8="rgb8")

    class config:
        def __init__(self):
            self.streams = []

        def enable_stream(self, *args):
            self.streams.append(args)

    class align:
        def __init__(self, to):
            log.append(("align", to))

        def process(self, frameset):
            log.append(("aligned",))
            return frameset

    class pipeline:
        def __init__(self):
            self.queue = list(frames)

        def start(self, cfg):
            log.append(("start", cfg.streams))
            stream_profile = types.SimpleNamespace(as_video_stream_profile=lambda: types.SimpleNamespace(
                get_intrinsics=lambda: intrinsics))
            sensor = types.SimpleNamespace(get_depth_scale=lambda: metres_per_unit)
            return types.SimpleNamespace(get_device=lambda: types.SimpleNamespace(first_depth_sensor=lambda: sensor),
                                         get_stream=lambda which: stream_profile)

        def wait_for_frames(self):
            item = self.queue.pop(0) if self.queue else RuntimeError("Frame didn't arrive within 5000")
            if isinstance(item, Exception):
                raise item
            return FakeFrameset(*item)

        def stop(self):
            log.append(("stop",))

    rs.config, rs.align, rs.pipeline = config, align, pipeline
    return rs


def test_realsense_through_a_fake_pipeline_matches_the_folder_stream(setup, tmp_path, capsys, monkeypatch):
    root, checkpoint, frames = setup
    K = REAL275
    intrinsics = types.SimpleNamespace(fx=K.fx, fy=K.fy, ppx=K.cx, ppy=K.cy, width=640, height=480)
    replay, log = [], []
    for step in range(3):
        color = np.asarray(Image.open(frames / f"{step}_color.png"))
        depth = np.asarray(Image.open(frames / f"{step}_depth.png")).astype(np.uint16)
        replay.append((color, depth * 4))  # the device counts quarter millimetres
        if step == 0:
            replay.append(RuntimeError("Frame didn't arrive within 5000"))
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_pyrealsense2(replay, 0.00025, intrinsics, log))
    monkeypatch.delenv("DISPLAY", raising=False)
    out, record = tmp_path / "rs.jsonl", tmp_path / "recorded"
    code, captured = run_stream(["--realsense", "--detector", f"{root / 'stub_detector.py'}:detect", "--checkpoint",
                                 str(checkpoint), "--out", str(out), "--max-frames", "4", "--record", str(record)],
                                capsys)
    assert code == 1 and "no display" in captured.err
    assert log[0] == ("start", [("depth", 640, 480, "z16", 30), ("color", 640, 480, "rgb8", 30)])
    assert ("align", "color") in log and log[-1] == ("stop",)
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [("error" in r) for r in lines] == [False, True, False, False]
    # the same frame from the folder (mm, K from intrinsics.json) at the same frame index: the same poses
    folder_out = tmp_path / "folder.jsonl"
    assert main(["predict", "--stream", str(frames), "--detector", f"{root / 'stub_detector.py'}:detect",
                 "--checkpoint", str(checkpoint), "--out", str(folder_out), "--max-frames", "4"]) == 0
    folder_lines = [json.loads(line) for line in folder_out.read_text().splitlines()]
    assert len(lines[0]["objects"]) == len(folder_lines[0]["objects"]) == 5
    for a, b in zip(lines[0]["objects"], folder_lines[0]["objects"]):
        np.testing.assert_allclose(a["translation"], b["translation"], atol=1e-6)
        np.testing.assert_allclose(a["rotation"], b["rotation"], atol=1e-5)
    assert [o["category"] for o in lines[2]["objects"]] == [o["category"] for o in folder_lines[1]["objects"]]
    # --record wrote a --stream folder of the good frames with the device's camera
    saved = json.loads((record / "intrinsics.json").read_text())
    assert saved["depth_scale"] == pytest.approx(4000.0) and saved["fx"] == pytest.approx(K.fx)
    assert sorted(p.name for p in record.glob("*_depth.png")) == ["000000_depth.png", "000002_depth.png",
                                                                  "000003_depth.png"]
    np.testing.assert_array_equal(np.asarray(Image.open(record / "000000_depth.png")), replay[0][1])
    # a second recording never overwrites the first
    assert main(["predict", "--realsense", "--detector", f"{root / 'stub_detector.py'}:detect", "--checkpoint",
                 str(checkpoint), "--record", str(record)]) == 2


def test_realsense_without_pyrealsense2_gives_the_install_hint(setup, caplog, monkeypatch):
    root, checkpoint, _ = setup
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import fails as if not installed
    assert main(["predict", "--realsense", "--detector", f"{root / 'stub_detector.py'}:detect", "--checkpoint",
                 str(checkpoint)]) == 2
    assert "pip install 'hspose[camera]'" in caplog.records[-1].getMessage()


def test_depth_dir_with_a_detector_on_the_colour_folder(setup, tmp_path):
    root, checkpoint, frames = setup
    depth_dir, color_dir = tmp_path / "depth", tmp_path / "color"
    depth_dir.mkdir()
    color_dir.mkdir()
    for step in (0, 1):
        (depth_dir / f"{step}.png").write_bytes((frames / f"{step}_depth.png").read_bytes())
        (color_dir / f"{step}_color.png").write_bytes((frames / f"{step}_color.png").read_bytes())
    out = tmp_path / "all.json"
    assert main(["predict", "--depth-dir", str(depth_dir), "--color", str(color_dir), "--intrinsics", "real275",
                 "--detector", f"{root / 'stub_detector.py'}:detect", "--checkpoint", str(checkpoint),
                 "--out", str(out), "--viz", str(tmp_path / "viz")]) == 0
    data = json.loads(out.read_text())
    assert [f["frame"] for f in data["frames"]] == ["0", "1"] and data["failed"] == []
    assert all([o["score"] for o in f["objects"]] == SCORES for f in data["frames"])
    assert sorted(p.name for p in (tmp_path / "viz").iterdir()) == ["0.png", "1.png"]
