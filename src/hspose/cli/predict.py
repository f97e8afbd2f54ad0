"""hspose predict: poses and sizes of segmented objects in your own depth images.

One frame::

    hspose predict --depth D.png --intrinsics real275 --masks M.png --categories mug bowl \\
        --checkpoint model.pt --out poses.json --color C.png --viz overlay.png

A mask PNG is an instance-id image (0 and 255 are background); its ids, sorted, are matched to
``--categories`` in order, or explicitly with ``ID=name`` entries (``--categories 3=mug 1=bowl``).
``--detections results.pkl`` reads a DualPoseNet / NOCS segmentation pickle instead (masks,
classes, scores and boxes). A directory of frames: ``--depth-dir`` with ``--masks``/``--detections``/
``--color`` naming folders holding files of the same names (or ``<frame>_mask.png``,
``<frame>_color.png``, ``<frame>.pkl``, ``results_*_<frame>.pkl``), ``--out`` one JSON for all frames and
``--viz`` a folder of overlays. ``--checkpoint`` takes an hspose checkpoint, an official HS-Pose
``model.pth`` or an ``.onnx`` file from ``hspose export``.
"""

from __future__ import annotations

NAME = "predict"
HELP = "estimate 6D poses and sizes from depth + instance masks (one frame or a folder of frames)"


def add_arguments(parser):
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--depth", help="depth PNG (16-bit, units of 1/--depth-scale m)")
    source.add_argument("--depth-dir", help="folder of depth PNGs (one frame each)")
    parser.add_argument("--intrinsics", required=True, help="K.json ({fx, fy, cx, cy} or {K}), real275 or camera25")
    objects = parser.add_mutually_exclusive_group(required=True)
    objects.add_argument("--masks", help="instance-id mask PNG (a folder with --depth-dir)")
    objects.add_argument("--detections", help="DualPoseNet segmentation results .pkl (a folder with --depth-dir)")
    parser.add_argument("--categories", nargs="+", help="category of each mask id, in sorted id order, or ID=name")
    parser.add_argument("--checkpoint", required=True, help="hspose .pt, official model.pth, or exported .onnx")
    parser.add_argument("--out", required=True, help="output JSON")
    parser.add_argument("--color", help="colour image for the overlay (a folder with --depth-dir)")
    parser.add_argument("--viz", help="overlay PNG with the 3D boxes and axes (a folder with --depth-dir)")
    parser.add_argument("--depth-scale", type=float, default=1000.0, help="depth units per metre (default 1000: mm)")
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
    return resolve_intrinsics(Intrinsics.from_json(value))


def _mask_objects(path, categories):
    """(M, H, W) bool masks, category names, the instance ids, from an instance-id PNG."""
    import numpy as np

    from hspose.data.camera import read_png

    ids = read_png(path, "mask PNG")
    if ids.ndim == 3:
        ids = ids[:, :, 0]
    present = [int(i) for i in np.unique(ids) if i not in (0, 255)]
    if not categories:
        raise ValueError("--masks needs --categories (one per instance id)")
    if all("=" in c for c in categories):
        pairs = [c.split("=", 1) for c in categories]
        try:
            table = {int(k): v for k, v in pairs}
        except ValueError:
            raise ValueError(f"--categories: ID=name entries need integer ids, got {categories}") from None
        missing = sorted(set(table) - set(present))
        if missing:
            raise ValueError(f"{path}: instance ids {missing} named in --categories are not in the mask")
        chosen = sorted(table)
        names = [table[i] for i in chosen]
    else:
        if len(categories) != len(present):
            raise ValueError(f"{path}: {len(present)} instance ids {present} but {len(categories)} categories given")
        chosen, names = present, list(categories)
    masks = ids[None] == np.asarray(chosen).reshape(-1, 1, 1)
    return masks, names, chosen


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


def _frame_record(poses, K, ids, detection: bool):
    import numpy as np

    from hspose.categories import CATEGORY_NAMES
    from hspose.evaluation.visualize import box_corners, project_points

    def clean(array):
        return [[None if not np.isfinite(v) else float(v) for v in row] for row in np.atleast_2d(array)]

    key = "detection" if detection else "instance_id"
    objects = []
    for index, pose in zip(poses.indices, poses):
        corners = box_corners(pose.size) @ pose.rotation.T + pose.translation
        image = project_points(corners, K)
        image[corners[:, 2] <= 0] = np.nan
        objects.append({
            key: int(ids[index]),
            "category": CATEGORY_NAMES[pose.category], "category_id": pose.category, "score": pose.score,
            "rotation": pose.rotation.tolist(), "translation": pose.translation.tolist(), "size": pose.size.tolist(),
            "corners_camera": corners.tolist(), "corners_image": clean(image),
        })
    skipped = [{key: int(ids[s.index]), "category": CATEGORY_NAMES[s.category], "reason": s.reason}
               for s in poses.skipped]
    return {"objects": objects, "skipped": skipped}


def _overlay(poses, K, depth, color_path):
    import numpy as np

    from hspose.data.camera import read_png
    from hspose.evaluation.visualize import draw_pose_boxes

    if color_path is not None:
        image = read_png(color_path, "colour image")
        if image.ndim == 2:
            image = np.repeat(image[:, :, None], 3, axis=2)
        image = np.ascontiguousarray(image[:, :, :3]).astype(np.uint8)
        if image.shape[:2] != depth.shape:
            raise ValueError(f"{color_path}: colour image {image.shape[:2]} differs from the depth image {depth.shape}")
    else:
        valid = np.isfinite(depth) & (depth > 0)
        grey = np.zeros(depth.shape, np.uint8)
        if valid.any():
            lo, hi = np.percentile(depth[valid], [1, 99])
            grey[valid] = (255 - 200 * np.clip((depth[valid] - lo) / max(hi - lo, 1e-9), 0, 1)).astype(np.uint8)
        image = np.repeat(grey[:, :, None], 3, axis=2)
    if not len(poses):
        return image
    return draw_pose_boxes(image, K, np.stack([p.rotation for p in poses]), np.stack([p.translation for p in poses]),
                           np.stack([p.size for p in poses]), draw_axes=True)


def run(args) -> int:
    import json
    from pathlib import Path

    import numpy as np
    from PIL import Image
    from tqdm import tqdm

    from hspose.categories import from_nocs_class_id
    from hspose.data.camera import load_depth
    from hspose.data.nocs import read_detections
    from hspose.inference import PoseEstimator

    K = _intrinsics(args.intrinsics)
    if args.categories and args.detections:
        raise ValueError("--categories goes with --masks; a detections pickle has its own classes")
    if args.depth_dir:
        depth_dir = Path(args.depth_dir)
        if not depth_dir.is_dir():
            raise FileNotFoundError(f"--depth-dir not found: {depth_dir}")
        depth_files = sorted(depth_dir.glob("*.png"))
        if not depth_files:
            raise ValueError(f"--depth-dir {depth_dir} holds no PNG files")
    else:
        depth_files = [Path(args.depth)]

    checkpoint = Path(args.checkpoint)
    if checkpoint.suffix == ".onnx":
        if not checkpoint.is_file():
            raise FileNotFoundError(f"ONNX model not found: {checkpoint}")
        estimator = PoseEstimator.from_onnx(checkpoint, seed=args.seed, threads=args.threads)
    else:
        estimator = PoseEstimator.from_checkpoint(checkpoint, device=args.device, seed=args.seed, threads=args.threads)

    records = []
    many = args.depth_dir is not None
    if many and args.viz:
        Path(args.viz).mkdir(parents=True, exist_ok=True)
    for index, depth_path in enumerate(tqdm(depth_files, desc="predict", unit="frame", disable=not many)):
        frame = depth_path.stem[:-6] if depth_path.stem.endswith("_depth") else depth_path.stem
        depth = load_depth(depth_path)
        color = args.color
        if many:
            color = _find(args.color, depth_path.name, frame, ["{}_color.png", "{}_color.jpg"], "colour image") \
                if args.color else None
        if args.detections:
            det_path = _find(args.detections, depth_path.name, frame, ["{}.pkl", "results_*_{}.pkl"], "detections") \
                if many else Path(args.detections)
            det = read_detections(det_path)
            masks = det["pred_masks"]
            categories = [from_nocs_class_id(c) for c in det["pred_class_ids"]]
            ids = np.arange(len(masks))
            extra = {"scores": det["pred_scores"], "bboxes": det["pred_bboxes"]}
        else:
            mask_path = _find(args.masks, depth_path.name, frame, ["{}_mask.png", "{}.png"], "mask PNG") \
                if many else Path(args.masks)
            masks, categories, ids = _mask_objects(mask_path, args.categories)
            extra = {}
        if masks.shape[1:] != depth.shape:
            raise ValueError(f"masks of frame {frame!r} are {masks.shape[1:]}, the depth image {depth.shape}")
        poses = estimator.estimate(depth, K, masks, categories, depth_scale=args.depth_scale, frame_index=index,
                                   **extra)
        record = {"frame": frame, "depth": str(depth_path), **_frame_record(poses, K, ids, bool(args.detections))}
        records.append(record)
        if args.viz:
            target = Path(args.viz) / f"{frame}.png" if many else Path(args.viz)
            target.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(_overlay(poses, K, depth, color)).save(target)
        if not many:
            print(f"{frame}: {len(poses)} poses, {len(poses.skipped)} skipped")

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"intrinsics": K.tolist(), "frames": records} if many else {"intrinsics": K.tolist(), **records[0]}
    out.write_text(json.dumps(payload, indent=1))
    print(f"wrote {out} ({sum(len(r['objects']) for r in records)} poses in {len(records)} frame(s))")
    return 0
