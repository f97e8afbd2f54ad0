"""RGB-D streams: frame sources (a folder, a RealSense camera), per-frame prediction, pose tracking.

Level 4, beside :mod:`hspose.inference` and :mod:`hspose.detect`.
"""

from hspose.stream.pipeline import StreamSummary, frame_record, overlay, predict_frame, run_stream, write_png
from hspose.stream.sources import BadFrame, Frame, RealSenseSource, folder_frames, folder_pairs
from hspose.stream.track import PoseTracker, Track, chordal_mean

__all__ = [
    "BadFrame",
    "Frame",
    "PoseTracker",
    "RealSenseSource",
    "StreamSummary",
    "Track",
    "chordal_mean",
    "folder_frames",
    "folder_pairs",
    "frame_record",
    "overlay",
    "predict_frame",
    "run_stream",
    "write_png",
]
