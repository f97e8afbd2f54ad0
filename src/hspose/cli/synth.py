"""``hspose synth``: write a synthetic REAL275-format dataset (resumable, seeded)."""

from __future__ import annotations

NAME = "synth"
HELP = "generate a synthetic dataset in the REAL275 (NOCS) on-disk format"

_SWITCHES = ("axial_noise", "disparity_quantization", "grazing_dropout", "edge_artifacts", "holes")


def add_arguments(parser) -> None:
    parser.add_argument("--out", required=True, help="output folder (the NOCS data root)")
    parser.add_argument("--train-frames", type=int, required=True, help="frames under Real/train")
    parser.add_argument("--test-frames", type=int, required=True, help="frames under Real/test")
    parser.add_argument("--seed", type=int, default=0, help="seed; the same seed gives byte-identical files")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (<= 1: in-process)")
    parser.add_argument(
        "--camera-intrinsics",
        choices=("real", "camera"),
        default="real",
        help="REAL275 (591.0125/590.16775/322.525/244.11084) or CAMERA25 (577.5/577.5/319.5/239.5)",
    )
    parser.add_argument("--frames-per-scene", type=int, default=20, help="views per tabletop layout")
    parser.add_argument("--train-instances", type=int, default=8, help="train instances per category")
    parser.add_argument("--test-instances", type=int, default=3, help="test instances per category")
    parser.add_argument(
        "--outlier-ratio",
        type=float,
        default=0.0,
        help="background pixels mixed into each detection mask, as a fraction of its size",
    )
    parser.add_argument("--no-noise", action="store_true", help="exact depth (millimetre rounding only)")
    for switch in _SWITCHES:
        parser.add_argument(
            f"--no-{switch.replace('_', '-')}", action="store_true", help=f"turn off {switch}"
        )
    parser.add_argument("--backend", choices=("embree", "numpy"), default="embree", help="ray caster")


def run(args) -> int:
    from hspose.synth import generate_dataset

    options = {switch: not getattr(args, f"no_{switch}") for switch in _SWITCHES}
    manifest = generate_dataset(
        args.out,
        args.train_frames,
        args.test_frames,
        args.seed,
        workers=args.workers,
        intrinsics=args.camera_intrinsics,
        progress=True,
        frames_per_scene=args.frames_per_scene,
        train_instances=args.train_instances,
        test_instances=args.test_instances,
        outlier_ratio=args.outlier_ratio,
        noise=not args.no_noise,
        backend=args.backend,
        **options,
    )
    counts, timing = manifest["counts"], manifest["timing"]
    print(
        f"wrote {counts['frames_written']} frames ({counts['frames_skipped']} already done) to {args.out} "
        f"in {timing['seconds']:.1f} s"
    )
    return 0
