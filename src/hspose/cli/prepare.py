"""``hspose prepare``: preprocess a raw NOCS (or synthetic) tree, or validate a preprocessed one."""

from __future__ import annotations

import argparse

NAME = "prepare"
HELP = "make model pickles, per-frame labels, lists and a manifest from the raw NOCS layout"


def _shard(text: str) -> tuple[int, int]:
    try:
        index, count = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard must be I/N, e.g. 0/4, got {text!r}") from None
    if not 0 <= index < count:
        raise argparse.ArgumentTypeError(f"--shard I/N needs 0 <= I < N, got {text!r}")
    return index, count


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--root", required=True, help="dataset root holding CAMERA/, Real/, obj_models/, gts/"
    )
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument(
        "--shard",
        type=_shard,
        default=(0, 1),
        metavar="I/N",
        help="process frames I, I+N, I+2N, … (run --merge once all shards are done)",
    )
    parser.add_argument(
        "--merge", action="store_true", help="merge the shard journals into lists and manifest"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the RANSAC and model sampling (default 0)"
    )
    parser.add_argument(
        "--redo",
        action="store_true",
        help="ignore the journal and the model pickles and prepare every frame and model again "
        "(without it, frames already done are re-checked and only changed or broken ones redone)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    from hspose.prepare import PrepareConfig, prepare

    manifest = prepare(
        args.root,
        workers=max(1, args.workers),
        shard=args.shard,
        merge=args.merge,
        config=PrepareConfig(seed=args.seed),
        progress=not args.no_progress,
        redo=args.redo,
    )
    if manifest["mode"] == "validate":
        print(f"validated {manifest['frames_listed']}: {len(manifest['problems'])} problem(s)")
        for problem in manifest["problems"][:20]:
            print(f"  {problem['file']}: {problem['reason']}")
        return 1 if manifest["problems"] else 0
    if manifest["mode"] == "shard":
        print(
            f"shard {manifest['shard']} done ({manifest['frames']} frames); "
            "run with --merge when all are done"
        )
        return 0
    for redone in manifest.get("frames_redone", []):
        print(f"redone {redone['frame']}: {redone['reason']}")
    for split, counts in manifest["splits"].items():
        print(f"{split}: {counts['kept']}/{counts['frames']} frames kept")
    print(
        f"dropped: {len(manifest['frames_dropped'])} frames, {len(manifest['instances_dropped'])} instances, "
        f"{len(manifest['models_dropped'])} models (see prepare_manifest.json)"
    )
    for name, check in manifest["handle_visibility"].items():
        print(f"mug handle visibility {name}: {check['agree']}/{check['total']} agree")
    return 0
