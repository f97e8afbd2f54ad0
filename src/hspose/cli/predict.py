"""hspose predict: poses and sizes of the objects in your own RGB-D frames.

One frame, masks from a file or from a detector::

    hspose predict --depth D.png --intrinsics real275 --masks M.png --categories mug bowl \\
        --checkpoint model.pt --out poses.json --color C.png --viz overlay.png
    hspose predict --depth D.png --color C.png --intrinsics K.json --detector maskrcnn-coco \\
        --checkpoint model.pt --out poses.json --viz overlay.png

A mask PNG is an instance-id image (0 and 255 are background); its ids, sorted, are matched to
``--categories`` in order, or explicitly with ``ID=name`` entries (``--categories 3=mug 1=bowl``).
``--detections results.pkl`` reads a DualPoseNet / NOCS segmentation pickle instead (masks,
classes, scores and boxes). ``--detector`` runs a detector on the colour image: ``maskrcnn-coco``
(torchvision's COCO Mask R-CNN, extra ``hspose[detect]``) or any Python callable
``module:callable`` / ``file.py:callable`` (see :mod:`hspose.detect`).

A directory of frames: ``--depth-dir`` with ``--masks``/``--detections``/``--color`` naming folders
holding files of the same names (or ``<frame>_mask.png``, ``<frame>_color.png``, ``<frame>.pkl``,
``results_*_<frame>.pkl``), ``--out`` one JSON for all frames and ``--viz`` a folder of overlays.
A frame that fails is reported by name, the others go on, and the exit code is 1.

A stream: ``--stream DIR`` (an ordered folder of colour/depth pairs, see :mod:`hspose.stream.sources`)
or ``--realsense`` (extra ``hspose[camera]``) with ``--detector``; one JSON line per frame on
stdout or ``--out``, a live frames/s on stderr, ``--track`` to smooth each object's pose.
``--checkpoint`` takes an hspose checkpoint, an official HS-Pose ``model.pth`` or an ``.onnx`` file.
"""

from __future__ import annotations

NAME = "predict"
HELP = "estimate 6D poses and sizes from RGB-D frames: one frame, a folder, a stream or a RealSense camera"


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


def _intrinsics(value):
    from pathlib import Path

    from hspose.data.camera import Intrinsics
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


def _find(folder, depth_name, frame, patterns, what):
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


def _validate(args):
    """Every combination refused before any model is loaded or any work done."""
    from pathlib import Path

    from hspose.cli._outputs import check_writable_file, check_writable_folder

    streaming = bool(args.stream or args.realsense)
    if args.categories and not args.masks:
        raise ValueError("--categories goes with --masks; detections carry their own classes")
    if streaming:
        if not args.detector:
            raise ValueError("--stream and --realsense need --detector (maskrcnn-coco or module:callable)")
        if args.color:
            raise ValueError("--color is not used with --stream/--realsense (the colour comes with each frame)")
    else:
        if not (args.masks or args.detections or args.detector):
            raise ValueError("give the objects: --masks with --categories, --detections, or --detector")
        if args.detector and not args.color:
            raise ValueError("--detector runs on the colour image: give --color")
        if not args.intrinsics:
            raise ValueError("--intrinsics is required (K.json, real275 or camera25)")
        if not args.out:
            raise ValueError("--out is required (the output JSON)")
        if args.track:
            raise ValueError("--track smooths over a stream: use it with --stream or --realsense")
    if args.realsense and (args.intrinsics or args.depth_scale is not None):
        raise ValueError("--realsense reads the intrinsics and the depth scale from the device; drop "
                         "--intrinsics / --depth-scale")
    if args.record and not args.realsense:
        raise ValueError("--record goes with --realsense")
    if args.min_score is not None and not 0.0 <= args.min_score <= 1.0:
        raise ValueError(f"--min-score must be in [0, 1], got {args.min_score}")
    if args.depth_scale is not None and not args.depth_scale > 0:
        raise ValueError(f"--depth-scale must be positive, got {args.depth_scale}")
    if args.max_frames is not None and args.max_frames < 1:
        raise ValueError(f"--max-frames must be at least 1, got {args.max_frames}")
    if args.out:
        if streaming and Path(args.out).is_file() and Path(args.out).stat().st_size > 0:
            raise ValueError(f"--out {args.out}: exists and is not empty; a stream never overwrites earlier results, "
                             f"choose another name or remove it")
        check_writable_file(args.out, "--out")
    if args.viz:
        (check_writable_folder if (args.depth_dir or streaming) else check_writable_file)(args.viz, "--viz")
    if args.record:
        check_writable_folder(args.record, "--record")
        if any(Path(args.record).glob("*_depth.png")):
            raise ValueError(f"--record {args.record}: already holds a recording; choose a new folder")


def _estimator(args):
    from pathlib import Path

    from hspose.inference import MAX_DEPTH, PoseEstimator

    max_depth = MAX_DEPTH if args.max_depth is None else args.max_depth
    checkpoint = Path(args.checkpoint)
    if checkpoint.suffix == ".onnx":
        if not checkpoint.is_file():
            raise FileNotFoundError(f"ONNX model not found: {checkpoint}")
        return PoseEstimator.from_onnx(checkpoint, seed=args.seed, threads=args.threads, max_depth=max_depth)
    if args.threads is not None:
        from hspose.process import configure_process

        configure_process(threads=args.threads)  # the command's whole run: detector, preprocessing, network
    return PoseEstimator.from_checkpoint(checkpoint, device=args.device, seed=args.seed, max_depth=max_depth)


def _detector(args):
    """The --detector object and its default minimum score."""
    if args.detector == "maskrcnn-coco":
        from hspose.detect.maskrcnn import MaskRCNNDetector

        return MaskRCNNDetector(device=args.device, score_threshold=0.0), 0.5
    from hspose.detect import load_detector

    return load_detector(args.detector), 0.0


def _frame_objects(args, detector, many, depth_path, frame, color):
    """Detections of one --depth / --depth-dir frame."""
    from pathlib import Path

    from hspose.detect import as_detections, filter_detections, from_mask_png, from_pickle

    if args.detections:
        path = _find(args.detections, depth_path.name, frame, ["{}.pkl", "results_*_{}.pkl"], "detections") \
            if many else Path(args.detections)
        return from_pickle(path), str(path)
    if args.masks:
        path = _find(args.masks, depth_path.name, frame, ["{}_mask.png", "{}.png"], "mask PNG") \
            if many else Path(args.masks)
        return from_mask_png(path, args.categories), str(path)
    detections = as_detections(detector(color), color.shape[:2], f"--detector {args.detector}")
    return filter_detections(detections, args.min_score), f"--detector {args.detector}"


def _run_frames(args, estimator, detector) -> int:
    import logging
    from pathlib import Path

    from tqdm import tqdm

    from hspose.data.camera import load_depth_input, read_color
    from hspose.data.layout import natural_key
    from hspose.fileio import atomic_write_json
    from hspose.stream.pipeline import depth_preview, frame_record, overlay, write_png

    K = _intrinsics(args.intrinsics)
    depth_scale = 1000.0 if args.depth_scale is None else args.depth_scale
    many = args.depth_dir is not None
    if many:
        depth_dir = Path(args.depth_dir)
        if not depth_dir.is_dir():
            raise FileNotFoundError(f"--depth-dir not found: {depth_dir}")
        depth_files = sorted(depth_dir.glob("*.png"), key=lambda p: natural_key(p.name))
        if not depth_files:
            raise ValueError(f"--depth-dir {depth_dir} holds no PNG files")
    else:
        depth_files = [Path(args.depth)]

    records, failures = [], []
    for index, depth_path in enumerate(tqdm(depth_files, desc="predict", unit="frame", disable=not many)):
        frame = depth_path.stem[:-6] if depth_path.stem.endswith("_depth") else depth_path.stem
        try:
            depth = load_depth_input(depth_path, "depth PNG")
            color_path = (_find(args.color, depth_path.name, frame, ["{}_color.png", "{}_color.jpg"], "colour image")
                          if many else Path(args.color)) if args.color else None
            color = read_color(color_path) if color_path is not None else None
            if color is not None and color.shape[:2] != depth.shape:
                raise ValueError(f"{color_path}: colour image {color.shape[:2]} differs from the depth image "
                                 f"{depth.shape}")
            detections, where = _frame_objects(args, detector, many, depth_path, frame, color)
            if detections.masks.shape[1:] != depth.shape:
                raise ValueError(f"{where}: masks are {detections.masks.shape[1:]}, the depth image {depth.shape}")
            poses = estimator.estimate(depth, K, detections.masks, detections.categories, depth_scale=depth_scale,
                                       scores=detections.scores, bboxes=detections.boxes, frame_index=index)
        except (ValueError, OSError) as error:
            if not many:
                raise
            from hspose.cli import describe_os_error

            message = describe_os_error(error) if isinstance(error, OSError) else str(error)
            if str(depth_path) not in message:
                message = f"{depth_path}: {message}"
            failures.append({"frame": frame, "depth": str(depth_path), "error": message})
            logging.getLogger("hspose").error("frame %s failed: %s", frame, message)
            continue
        record = {"frame": frame, "depth": str(depth_path), **frame_record(poses, K, detections)}
        records.append(record)
        if args.viz:
            target = Path(args.viz) / f"{frame}.png" if many else Path(args.viz)
            image = color if color is not None else depth_preview(depth)
            write_png(target, overlay(image, K, [p.rotation for p in poses], [p.translation for p in poses],
                                      [p.size for p in poses], detections.masks))
        if not many:
            print(f"{frame}: {len(poses)} poses, {len(poses.skipped)} skipped")

    out = Path(args.out)
    if many:
        payload = {"intrinsics": K.tolist(), "frames": records, "failed": failures}
    else:
        payload = {"intrinsics": K.tolist(), **records[0]}
    atomic_write_json(out, payload, indent=1)
    print(f"wrote {out} ({sum(len(r['objects']) for r in records)} poses in {len(records)} frame(s)"
          + (f"; {len(failures)} frame(s) failed: {', '.join(f['frame'] for f in failures)}" if failures else "") + ")")
    return 1 if failures else 0


def _display():
    """A function showing an image in an OpenCV window (False when the user closes it), or None."""
    import os

    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return None
    try:
        import cv2
    except ImportError:
        return None

    def show(image):
        cv2.imshow("hspose", image[:, :, ::-1])
        return (cv2.waitKey(1) & 0xFF) not in (ord("q"), 27)

    try:
        cv2.namedWindow("hspose")
    except cv2.error:
        return None  # a headless OpenCV build
    return show


def _recorder(folder, source):
    """Wrap a frame source so that each good frame is also saved as a --stream folder pair."""
    from pathlib import Path

    from hspose.fileio import atomic_write_json
    from hspose.stream.pipeline import write_png
    from hspose.stream.sources import Frame

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    camera_written = False
    for frame in source:
        if isinstance(frame, Frame):
            if not camera_written:
                K = frame.K
                atomic_write_json(folder / "intrinsics.json", {
                    "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": frame.depth.shape[1],
                    "height": frame.depth.shape[0], "depth_scale": frame.depth_scale})
                camera_written = True
            write_png(folder / f"{frame.name}_color.png", frame.color)
            write_png(folder / f"{frame.name}_depth.png", frame.depth)
        yield frame


def _run_stream(args, estimator, detector) -> int:
    import contextlib
    import sys
    from itertools import islice

    from hspose.stream.pipeline import run_stream
    from hspose.stream.sources import RealSenseSource, folder_frames
    from hspose.stream.track import PoseTracker

    tracker = PoseTracker(alpha=args.track_alpha) if args.track else None
    show = None
    if args.realsense:
        source = RealSenseSource(width=args.size[0], height=args.size[1], max_frames=args.max_frames)
        frames = _recorder(args.record, source) if args.record else source
        show = None if args.no_window else _display()
        if show is None and not args.no_window:
            print("no display (or a headless OpenCV): writing JSON lines only", file=sys.stderr)
    else:
        K = _intrinsics(args.intrinsics) if args.intrinsics else None
        frames = folder_frames(args.stream, K, args.depth_scale)
        if args.max_frames is not None:
            frames = islice(frames, args.max_frames)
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


def run(args) -> int:
    _validate(args)
    detector, default_score = (None, 0.0)
    if args.detector:
        detector, default_score = _detector(args)
    if args.min_score is None:
        args.min_score = default_score
    estimator = _estimator(args)
    if args.stream or args.realsense:
        return _run_stream(args, estimator, detector)
    return _run_frames(args, estimator, detector)
