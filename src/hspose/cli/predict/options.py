"""The flags of ``hspose predict`` (one set for every mode) and what the modes build from them.

The checks here are the pieces each mode's ``check`` puts together, in the order the modes run
them, so one combination of flags always gets the same message.
"""

from __future__ import annotations

__all__ = ["add_arguments", "intrinsics", "find", "build_estimator", "build_detector", "check_categories",
           "check_no_record", "check_values", "check_out", "check_viz", "check_stream_objects"]


def add_arguments(parser):
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--depth", help="depth PNG (16-bit, units of 1/--depth-scale m)")
    source.add_argument("--depth-dir", help="folder of depth PNGs (one frame each)")
    source.add_argument("--stream", metavar="DIR", help="ordered folder of colour/depth pairs: JSON lines out")
    source.add_argument("--realsense", action="store_true", help="live Intel RealSense camera (hspose[camera])")
    parser.add_argument("--intrinsics", help="K.json ({fx, fy, cx, cy} or {K}), real275 or camera25 "
                                             "(--stream: default DIR/intrinsics.json; --realsense: from the device)")
    objects = parser.add_mutually_exclusive_group()
    objects.add_argument("--masks", help="instance-id mask PNG (a folder with --depth-dir)")
    objects.add_argument("--detections", help="DualPoseNet segmentation results .pkl (a folder with --depth-dir)")
    objects.add_argument("--detector", help="maskrcnn-coco, or module:callable / file.py:callable run on the "
                                            "colour image")
    parser.add_argument("--categories", nargs="+", help="category of each mask id, in sorted id order, or ID=name")
    parser.add_argument("--min-score", type=float, default=None,
                        help="drop detections scoring lower (default 0.5 for maskrcnn-coco, else 0)")
    parser.add_argument("--checkpoint", required=True, help="hspose .pt, official model.pth, or exported .onnx")
    parser.add_argument("--out", help="output JSON (--stream/--realsense: JSON lines, default stdout)")
    parser.add_argument("--color", help="colour image for the detector and the overlay (a folder with --depth-dir)")
    parser.add_argument("--viz", help="overlay PNG with masks, 3D boxes and axes (a folder with several frames)")
    parser.add_argument("--track", action="store_true", help="smooth each object's pose over the stream's frames")
    parser.add_argument("--track-alpha", type=float, default=0.4,
                        help="weight of a new observation in the smoothed pose (default 0.4)")
    parser.add_argument("--depth-scale", type=float, default=None,
                        help="depth units per metre (default 1000: mm; --realsense: from the device)")
    parser.add_argument("--max-depth", type=float, default=None, help="depth beyond this (m) is dropped (default 10)")
    parser.add_argument("--max-frames", type=int, default=None, help="stop after this many stream frames")
    parser.add_argument("--record", metavar="DIR", help="--realsense: also save the frames as a --stream folder")
    parser.add_argument("--no-window", action="store_true", help="--realsense: never open a window")
    parser.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"),
                        help="--realsense stream size (default 640 480)")
    parser.add_argument("--seed", type=int, default=0, help="seed of point sampling and pooling (default 0)")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default: the library default)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--precision", default="float32", choices=("float32", "bf16"),
                        help="float32 (default) or bf16: the heads' matrix products in bfloat16, faster on CPUs "
                             "with avx512_bf16/amx_bf16 and on recent GPUs; the encoder, neighbour search and "
                             "pose assembly stay float32/float64")


def intrinsics(value):
    """(3, 3) K of ``--intrinsics``: a named camera or a K.json file."""
    from pathlib import Path

    from hspose.geometry.camera import Intrinsics
    from hspose.inference import NAMED_INTRINSICS, resolve_intrinsics

    if value.lower() in NAMED_INTRINSICS:
        return resolve_intrinsics(value)
    if not Path(value).is_file():
        raise FileNotFoundError(f"--intrinsics: neither {', '.join(NAMED_INTRINSICS)} nor an existing file: {value}")
    try:
        return resolve_intrinsics(Intrinsics.from_json(value))
    except ValueError as error:
        message = str(error)
        raise ValueError(message if value in message else f"{value}: {message}") from None


def find(folder, depth_name, frame, patterns, what):
    """The file of ``frame`` in ``folder``: the depth file's own name, else the first of ``patterns``."""
    from pathlib import Path

    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{what} folder not found: {folder}")
    candidates = [folder / depth_name] + [p for pattern in patterns for p in sorted(folder.glob(pattern.format(frame)))]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    tried = ", ".join([depth_name] + [p.format(frame) for p in patterns])
    raise FileNotFoundError(f"no {what} for frame {frame!r} in {folder} (tried {tried})")


def build_estimator(args):
    """The PoseEstimator of ``--checkpoint``; ``--threads`` sets torch's count for the whole command."""
    from pathlib import Path

    from hspose.inference import MAX_DEPTH, PoseEstimator

    max_depth = MAX_DEPTH if args.max_depth is None else args.max_depth
    checkpoint = Path(args.checkpoint)
    if checkpoint.suffix.lower() == ".onnx":
        if not checkpoint.is_file():
            raise FileNotFoundError(f"ONNX model not found: {checkpoint}")
        return PoseEstimator.from_onnx(checkpoint, seed=args.seed, threads=args.threads, max_depth=max_depth)
    if args.threads is not None:
        from hspose.process import configure_process

        configure_process(threads=args.threads)  # the command's whole run: detector, preprocessing, network
    return PoseEstimator.from_checkpoint(checkpoint, device=args.device, seed=args.seed, max_depth=max_depth,
                                         precision=args.precision)


def build_detector(args):
    """The --detector object and its default minimum score."""
    if args.detector == "maskrcnn-coco":
        from hspose.detect.maskrcnn import MaskRCNNDetector

        return MaskRCNNDetector(device=args.device, score_threshold=0.0), 0.5
    from hspose.detect import load_detector

    return load_detector(args.detector), 0.0


def check_categories(args) -> None:
    if args.categories and not args.masks:
        raise ValueError("--categories goes with --masks; detections carry their own classes")


def check_stream_objects(args) -> None:
    """--stream and --realsense: a detector on each frame's own colour image."""
    if not args.detector:
        raise ValueError("--stream and --realsense need --detector (maskrcnn-coco or module:callable)")
    if args.color:
        raise ValueError("--color is not used with --stream/--realsense (the colour comes with each frame)")


def check_no_record(args) -> None:
    if args.record:
        raise ValueError("--record goes with --realsense")


def check_values(args) -> None:
    if args.min_score is not None and not 0.0 <= args.min_score <= 1.0:
        raise ValueError(f"--min-score must be in [0, 1], got {args.min_score}")
    if args.depth_scale is not None and not args.depth_scale > 0:
        raise ValueError(f"--depth-scale must be positive, got {args.depth_scale}")
    if args.max_frames is not None and args.max_frames < 1:
        raise ValueError(f"--max-frames must be at least 1, got {args.max_frames}")
    if args.precision != "float32" and args.checkpoint.lower().endswith(".onnx"):
        raise ValueError(f"--precision {args.precision} applies to PyTorch checkpoints; an exported .onnx graph "
                         f"runs in float32 ({args.checkpoint})")


def check_out(args, lines: bool) -> None:
    """``--out`` writable; a JSON-lines output (``lines``) never overwrites earlier results."""
    from pathlib import Path

    from hspose.cli._outputs import check_writable_file

    if not args.out:
        return
    if lines and Path(args.out).is_file() and Path(args.out).stat().st_size > 0:
        raise ValueError(f"--out {args.out}: exists and is not empty; a stream never overwrites earlier results, "
                         f"choose another name or remove it")
    check_writable_file(args.out, "--out")


def check_viz(args, folder: bool) -> None:
    """``--viz`` writable: one overlay file, or a ``folder`` of them."""
    from hspose.cli._outputs import check_writable_file, check_writable_folder

    if args.viz:
        (check_writable_folder if folder else check_writable_file)(args.viz, "--viz")
