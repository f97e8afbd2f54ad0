"""One frame through detector → pose network (→ tracker), as a JSON record and an overlay; and the
stream loop that writes one JSON line per frame."""

from __future__ import annotations

import io
import json
import logging
import sys
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from hspose.categories import CATEGORY_NAMES
from hspose.detect.base import Detections, as_detections
from hspose.evaluation.visualize import box_corners, draw_masks, draw_pose_boxes, instance_colours, project_points
from hspose.fileio import atomic_write_bytes
from hspose.stream.sources import BadFrame, Frame
from hspose.stream.track import PoseTracker

__all__ = ["frame_record", "overlay", "depth_preview", "write_png", "predict_frame", "run_stream", "StreamSummary"]

log = logging.getLogger(__name__)


def frame_record(poses, K, detections: Detections, tracks=None) -> dict:
    """JSON-ready objects and skips of one frame (``tracks`` adds the track id and the raw pose)."""

    def clean(array):
        return [[None if not np.isfinite(v) else float(v) for v in row] for row in np.atleast_2d(array)]

    key = detections.id_key
    ids = np.arange(len(detections)) if detections.ids is None else np.asarray(detections.ids)
    objects = []
    for row, (index, pose) in enumerate(zip(poses.indices, poses)):
        rotation, translation, size = pose.rotation, pose.translation, pose.size
        entry = {key: int(ids[index]), "category": CATEGORY_NAMES[pose.category], "category_id": pose.category,
                 "score": pose.score}
        if tracks is not None:
            track = tracks[row]
            entry["track_id"] = track.track_id
            entry["raw"] = {"rotation": rotation.tolist(), "translation": translation.tolist(), "size": size.tolist()}
            rotation, translation, size = track.rotation, track.translation, track.size
        corners = box_corners(size) @ rotation.T + translation
        image = project_points(corners, K)
        image[corners[:, 2] <= 0] = np.nan
        entry.update({"rotation": rotation.tolist(), "translation": translation.tolist(), "size": size.tolist(),
                      "corners_camera": corners.tolist(), "corners_image": clean(image)})
        objects.append(entry)
    skipped = [{key: int(ids[s.index]), "category": CATEGORY_NAMES[s.category], "reason": s.reason}
               for s in poses.skipped]
    record = {"objects": objects, "skipped": skipped}
    if poses.warnings:
        record["warnings"] = list(poses.warnings)
    return record


def depth_preview(depth: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 grey rendering of a depth image (near is bright), for overlays without colour."""
    valid = np.isfinite(depth) & (depth > 0)
    grey = np.zeros(depth.shape, np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
        grey[valid] = (255 - 200 * np.clip((depth[valid] - lo) / max(hi - lo, 1e-9), 0, 1)).astype(np.uint8)
    return np.repeat(grey[:, :, None], 3, axis=2)


def overlay(image: np.ndarray, K, rotations, translations, sizes, masks=None) -> np.ndarray:
    """The image with the detector's masks tinted (when given) and the posed 3D boxes and axes drawn."""
    if masks is not None and len(masks):
        image = draw_masks(image, masks, instance_colours(len(masks)))
    if len(rotations) == 0:
        return np.asarray(image)
    return draw_pose_boxes(image, K, np.stack(rotations), np.stack(translations), np.stack(sizes), draw_axes=True)


def write_png(path, image: np.ndarray) -> Path:
    """Encode in memory, write atomically (an interrupted write never replaces a good file)."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return atomic_write_bytes(path, buffer.getvalue(), fsync=False)


def predict_frame(frame: Frame, detector, estimator, frame_index: int, tracker: PoseTracker | None = None,
                  min_score: float = 0.0):
    """Detect, estimate (and track) one frame. Returns (record, overlay inputs, timings in s)."""
    from hspose.detect.base import filter_detections
    from hspose.geometry.image_boxes import bbox_from_mask

    tic = time.perf_counter()
    detections = filter_detections(as_detections(detector(frame.color), frame.depth.shape), min_score)
    detector_s = time.perf_counter() - tic
    poses = estimator.estimate(frame.depth, frame.K, detections.masks, detections.categories,
                               depth_scale=frame.depth_scale, scores=detections.scores, bboxes=detections.boxes,
                               frame_index=frame_index)
    tracks = None
    if tracker is not None:
        boxes = [detections.boxes[i] if detections.boxes is not None else bbox_from_mask(detections.masks[i])
                 for i in poses.indices]
        tracks = tracker.update([p.category for p in poses], boxes, [p.rotation for p in poses],
                                [p.translation for p in poses], [p.size for p in poses])
    record = frame_record(poses, frame.K, detections, tracks)
    timings = {"detector": detector_s, **estimator.last_timings}
    return record, detections, timings


class StreamSummary:
    def __init__(self):
        self.frames = 0
        self.bad: list[tuple[str, str]] = []
        self.seconds = 0.0


def _progress_line(summary: StreamSummary, timings: dict, stream) -> None:
    rate = summary.frames / summary.seconds if summary.seconds > 0 else 0.0
    parts = " ".join(f"{k} {1000 * v:.0f} ms" for k, v in timings.items() if k in ("detector", "preprocess", "network"))
    text = f"{summary.frames} frames, {rate:.2f} frames/s ({parts}), {len(summary.bad)} bad"
    if getattr(stream, "isatty", lambda: False)():
        stream.write("\r" + text + "   ")
    else:
        stream.write(text + "\n")
    stream.flush()


def run_stream(frames: Iterable[Frame | BadFrame], detector, estimator, out, *, tracker: PoseTracker | None = None,
               viz_dir=None, min_score: float = 0.0, progress=None, show=None) -> StreamSummary:
    """Run every frame; write one JSON line per frame to ``out`` (a text file object), flushed.

    A :class:`BadFrame`, or a frame whose detection or estimation fails with ValueError, is written
    as ``{"frame": name, "error": message}``, logged, and the stream goes on. ``progress`` (a text
    stream, stderr by default) gets a live frames/s line; ``show(image) -> bool`` displays each
    overlay and returns False to stop.
    """
    progress = sys.stderr if progress is None else progress
    summary = StreamSummary()
    start = time.perf_counter()
    timings: dict = {}
    for index, frame in enumerate(frames):
        if isinstance(frame, BadFrame):
            record = {"frame": frame.name, "source": frame.source, "error": frame.error}
        else:
            try:
                body, detections, timings = predict_frame(frame, detector, estimator, index, tracker, min_score)
                record = {"frame": frame.name, "source": frame.source, **body,
                          "timings_ms": {k: round(1000 * v, 2) for k, v in timings.items()}}
            except ValueError as error:
                record = {"frame": frame.name, "source": frame.source, "error": str(error)}
        if "error" in record:
            summary.bad.append((record["frame"], record["error"]))
            log.error("frame %s (%s): %s", record["frame"], record["source"], record["error"])
        out.write(json.dumps(record) + "\n")
        out.flush()
        summary.frames += 1
        summary.seconds = time.perf_counter() - start
        if (viz_dir is not None or show is not None) and "error" not in record:
            image = overlay(frame.color, frame.K, [np.array(o["rotation"]) for o in record["objects"]],
                            [np.array(o["translation"]) for o in record["objects"]],
                            [np.array(o["size"]) for o in record["objects"]], detections.masks)
            if viz_dir is not None:
                write_png(Path(viz_dir) / f"{frame.name}.png", image)
            if show is not None and show(image) is False:
                break
        _progress_line(summary, timings, progress)
    if getattr(progress, "isatty", lambda: False)():
        progress.write("\n")
    return summary
