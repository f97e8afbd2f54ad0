"""``hspose predict --stream DIR``: an ordered folder of colour/depth pairs, one JSON line per frame.

A detector runs on each frame's colour image (``--detector``); the lines go to stdout or ``--out``,
a live frames/s to stderr, ``--track`` smooths each object's pose. The folder layouts are those of
:mod:`hspose.stream.sources`. Exit code 1 when a frame was bad (it is reported, the stream goes on).
"""

from __future__ import annotations

from . import options

__all__ = ["check", "run", "check_stream_outputs", "tracker", "predict_stream"]


def check_stream_outputs(args) -> None:
    """The value and output checks both stream modes run after their own."""
    options.check_values(args)
    options.check_out(args, lines=True)
    options.check_viz(args, folder=True)


def check(args) -> None:
    """Every refusal of this mode, before any model is loaded."""
    options.check_categories(args)
    options.check_stream_objects(args)
    options.check_no_record(args)
    check_stream_outputs(args)


def tracker(args):
    """The ``--track`` pose tracker, or None (built before the source opens: a bad alpha fails first)."""
    from hspose.stream.track import PoseTracker

    return PoseTracker(alpha=args.track_alpha) if args.track else None


def predict_stream(args, frames, estimator, detector, tracker, show=None) -> int:
    """Run the stream to its end (or Ctrl-C) and say how many frames it had; 1 when some were bad."""
    import contextlib
    import sys

    from hspose.stream.pipeline import run_stream

    with contextlib.ExitStack() as stack:
        out = stack.enter_context(open(args.out, "w")) if args.out else sys.stdout
        try:
            summary = run_stream(frames, detector, estimator, out, tracker=tracker, viz_dir=args.viz,
                                 min_score=args.min_score, show=show)
        except KeyboardInterrupt:
            print("\nstopped", file=sys.stderr)
            return 0
    bad = f"; {len(summary.bad)} bad frame(s): {', '.join(name for name, _ in summary.bad)}" if summary.bad else ""
    print(f"{summary.frames} frames in {summary.seconds:.1f} s{bad}", file=sys.stderr)
    return 1 if summary.bad else 0


def run(args, estimator, detector) -> int:
    from itertools import islice

    from hspose.stream.sources import folder_frames

    pose_tracker = tracker(args)
    K = options.intrinsics(args.intrinsics) if args.intrinsics else None
    frames = folder_frames(args.stream, K, args.depth_scale)
    if args.max_frames is not None:
        frames = islice(frames, args.max_frames)
    return predict_stream(args, frames, estimator, detector, pose_tracker)
