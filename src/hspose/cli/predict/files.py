"""What the two file modes share (``--depth`` one frame, ``--depth-dir`` a folder): one frame's poses."""

from __future__ import annotations

from . import options

__all__ = ["check_file_mode", "frame_name", "predict_file", "write_overlay", "write_results"]


def check_file_mode(args) -> None:
    """The refusals of --depth and --depth-dir, in the order every mode runs its checks."""
    options.check_categories(args)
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
    options.check_no_record(args)
    options.check_values(args)
    options.check_out(args, lines=False)


def frame_name(depth_path) -> str:
    """``0000`` of ``0000_depth.png``, else the file's stem."""
    return depth_path.stem[:-6] if depth_path.stem.endswith("_depth") else depth_path.stem


def _objects(args, detector, locate, depth_path, frame, color):
    """Detections of one frame and where they came from (for messages)."""
    from hspose.detect import as_detections, filter_detections, from_mask_png, from_pickle

    if args.detections:
        path = locate(args.detections, depth_path.name, frame, ["{}.pkl", "results_*_{}.pkl"], "detections")
        return from_pickle(path), str(path)
    if args.masks:
        path = locate(args.masks, depth_path.name, frame, ["{}_mask.png", "{}.png"], "mask PNG")
        return from_mask_png(path, args.categories), str(path)
    detections = as_detections(detector(color), color.shape[:2], f"--detector {args.detector}")
    return filter_detections(detections, args.min_score), f"--detector {args.detector}"


def predict_file(args, estimator, detector, K, depth_path, index: int, locate):
    """Read one frame's files, estimate its poses as evaluation frame ``index``.

    ``locate(option value, depth file name, frame, patterns, what)`` is the path of the frame's
    colour image / mask PNG / detection pickle: the value itself for one frame, a file of the
    named folder for many. Returns the frame's JSON record and what its overlay is drawn from.
    """
    from hspose.data.images import load_depth_input, read_color
    from hspose.stream.pipeline import frame_record

    frame = frame_name(depth_path)
    depth_scale = 1000.0 if args.depth_scale is None else args.depth_scale
    depth = load_depth_input(depth_path, "depth PNG")
    color_path = locate(args.color, depth_path.name, frame, ["{}_color.png", "{}_color.jpg"], "colour image") \
        if args.color else None
    color = read_color(color_path) if color_path is not None else None
    if color is not None and color.shape[:2] != depth.shape:
        raise ValueError(f"{color_path}: colour image {color.shape[:2]} differs from the depth image {depth.shape}")
    detections, where = _objects(args, detector, locate, depth_path, frame, color)
    if detections.masks.shape[1:] != depth.shape:
        raise ValueError(f"{where}: masks are {detections.masks.shape[1:]}, the depth image {depth.shape}")
    poses = estimator.estimate(depth, K, detections.masks, detections.categories, depth_scale=depth_scale,
                               scores=detections.scores, bboxes=detections.boxes, frame_index=index)
    record = {"frame": frame, "depth": str(depth_path), **frame_record(poses, K, detections)}
    return record, (poses, detections, color if color is not None else depth)


def write_overlay(path, K, drawn) -> None:
    """The overlay PNG of a :func:`predict_file` result: on the colour image, else a depth preview."""
    from hspose.stream.pipeline import depth_preview, overlay, write_png

    poses, detections, image = drawn
    if image.ndim == 2:
        image = depth_preview(image)
    write_png(path, overlay(image, K, [p.rotation for p in poses], [p.translation for p in poses],
                            [p.size for p in poses], detections.masks))


def write_results(out, payload: dict, records: list, failures: list) -> None:
    """Write the JSON and say what it holds (and which frames failed)."""
    from hspose.fileio import atomic_write_json

    atomic_write_json(out, payload, indent=1)
    print(f"wrote {out} ({sum(len(r['objects']) for r in records)} poses in {len(records)} frame(s)"
          + (f"; {len(failures)} frame(s) failed: {', '.join(f['frame'] for f in failures)}" if failures else "") + ")")
