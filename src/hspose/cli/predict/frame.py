"""``hspose predict --depth``: one frame, masks from a file or a detector, one JSON (and an overlay)."""

from __future__ import annotations

from . import files, options

__all__ = ["check", "run"]


def check(args) -> None:
    """Every refusal of this mode, before any model is loaded."""
    files.check_file_mode(args)
    options.check_viz(args, folder=False)


def _given(value, depth_name, frame, patterns, what):
    from pathlib import Path

    return Path(value)


def run(args, estimator, detector) -> int:
    from pathlib import Path

    K = options.intrinsics(args.intrinsics)
    record, drawn = files.predict_file(args, estimator, detector, K, Path(args.depth), 0, _given)
    if args.viz:
        files.write_overlay(Path(args.viz), K, drawn)
    poses = drawn[0]
    print(f"{record['frame']}: {len(poses)} poses, {len(poses.skipped)} skipped")
    files.write_results(Path(args.out), {"intrinsics": K.tolist(), **record}, [record], [])
    return 0
