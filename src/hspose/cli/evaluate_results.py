"""``hspose evaluate-results DIR``: score a directory of per-frame result pickles."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "evaluate-results"
HELP = "score a directory of per-frame result pickles (NOCS mAP, legacy and box IoU) and write a report"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "directory", type=Path, help="folder of per-frame result pickles (e.g. results_test_*.pkl)"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="report folder (default: DIR/../<DIR name>_report)"
    )
    parser.add_argument(
        "--iou",
        choices=("nocs", "box", "both"),
        default="both",
        help="IoU used for IoU-AP and pose matching: the legacy NOCS one, the true box IoU, or both",
    )
    parser.add_argument("--pattern", default="*.pkl", help="file-name pattern inside DIR (default *.pkl)")
    parser.add_argument("--title", default=None, help="report title")


def run(args: argparse.Namespace) -> int:
    from hspose.cli._outputs import check_writable_folder
    from hspose.evaluation import compute_nocs_map, load_frame_results
    from hspose.evaluation.report import format_table, write_report

    out = args.out if args.out is not None else args.directory.parent / f"{args.directory.name}_report"
    check_writable_folder(out, "--out")
    frames = load_frame_results(args.directory, args.pattern)
    nocs = compute_nocs_map(frames, iou="nocs") if args.iou in ("nocs", "both") else None
    box = compute_nocs_map(frames, iou="box") if args.iou in ("box", "both") else None
    primary = nocs if nocs is not None else box
    print(f"{len(frames)} frames from {args.directory}")
    print(format_table(primary, box if nocs is not None else None))
    report = write_report(out, nocs, box, title=args.title or f"Evaluation of {args.directory.name}")
    print(f"report: {report}")
    return 0
