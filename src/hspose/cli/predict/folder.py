"""``hspose predict --depth-dir``: every depth PNG of a folder; a frame that fails is reported, the rest go on.

``--masks``/``--detections``/``--color`` name folders holding files of the depth file's name, or
``<frame>_mask.png``, ``<frame>.pkl``/``results_*_<frame>.pkl``, ``<frame>_color.png``; ``--out``
is one JSON for all frames and ``--viz`` a folder of overlays. Exit code 1 when a frame failed.
"""

from __future__ import annotations

from . import files, options

__all__ = ["check", "run"]


def check(args) -> None:
    """Every refusal of this mode, before any model is loaded."""
    files.check_file_mode(args)
    options.check_viz(args, folder=True)


def _depth_files(folder):
    from pathlib import Path

    from hspose.nocs_layout import natural_key

    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"--depth-dir not found: {folder}")
    found = sorted(folder.glob("*.png"), key=lambda p: natural_key(p.name))
    if not found:
        raise ValueError(f"--depth-dir {folder} holds no PNG files")
    return found


def _failure(depth_path, frame, error) -> dict:
    from hspose.cli import describe_os_error

    message = describe_os_error(error) if isinstance(error, OSError) else str(error)
    if str(depth_path) not in message:
        message = f"{depth_path}: {message}"
    return {"frame": frame, "depth": str(depth_path), "error": message}


def run(args, estimator, detector) -> int:
    import logging
    from pathlib import Path

    from tqdm import tqdm

    K = options.intrinsics(args.intrinsics)
    records, failures = [], []
    for index, depth_path in enumerate(tqdm(_depth_files(args.depth_dir), desc="predict", unit="frame")):
        frame = files.frame_name(depth_path)
        try:
            record, drawn = files.predict_file(args, estimator, detector, K, depth_path, index, options.find)
        except (ValueError, OSError) as error:
            failures.append(_failure(depth_path, frame, error))
            logging.getLogger("hspose").error("frame %s failed: %s", frame, failures[-1]["error"])
            continue
        records.append(record)
        if args.viz:
            files.write_overlay(Path(args.viz) / f"{frame}.png", K, drawn)
    files.write_results(Path(args.out), {"intrinsics": K.tolist(), "frames": records, "failed": failures},
                        records, failures)
    return 1 if failures else 0
