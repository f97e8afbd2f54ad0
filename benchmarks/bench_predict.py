"""End-to-end latency of PoseEstimator.estimate (depth + 5 masks at 640x480 → poses) and its parts,
PyTorch eager vs ONNX Runtime, CPU, 2 threads, side by side in one run; then the per-frame parts of
the camera path (``hspose predict --stream``: detector, preprocessing, network).

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/bench_predict.py [--preset D0] [--repeats 10]
        [--official-repo PATH] [--limit-only]

First, the frame against its limits, side by side: the frame time from depth to poses
(``PoseEstimator.estimate``, fixed masks, 5 objects, 640x480), the official network alone on the
same five clouds (with ``--official-repo``, a checkout of Lynne-Zheng-Linfang/HS-Pose at 8bfc2ff:
its forward and ``generate_RT`` under ``torch.no_grad()``, in this process, so under the same
allocator setting: the estimator's heap retention), interleaved, medians; the FLOPs of the matrix
products of each network on those clouds; and the GEMM-bound time (hspose's network FLOPs over the
GEMM peak, a 4096² float32 ``torch.mm`` measured between rounds). With ``--official-repo`` both
networks load the same weights (the parity recipe's official state dict, converted for hspose).
``--limit-only`` stops after that table.

Parts: preprocessing (checks, crops, back-projection, sampling), network (the forward, pose
assembly included, as it is inside both graphs) and assembly (outputs → ObjectPose list).
Camera path: :func:`hspose.stream.predict_frame` on a 640x480 colour + depth frame, with
torchvision's COCO Mask R-CNN (``maskrcnn-coco``; random weights, no download: its latency does not
depend on the weights beyond the number of final detections), and with a detector that returns
fixed masks (the detector's cost is then only the output checks). Where the torchvision wheel's
compiled ops do not load (the PyPI wheel on torch+cpu), the tests' shim
(``tests/detect/torchvision_cpu_shim.py``: NMS and RoIAlign in plain PyTorch) stands in for them
and the row says so: an upper bound on what compiled ops take.
Weights are random (latency does not depend on them).
"""

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from speed_common import count_flops, gemm_peak_gflops, load_average, machine_line  # noqa: E402

from hspose.export import export_onnx  # noqa: E402
from hspose.geometry.camera import REAL275  # noqa: E402
from hspose.inference import PoseEstimator  # noqa: E402
from hspose.process import configure_process  # noqa: E402


def box_scene(height=480, width=640):
    """Five ray-cast boxes: depth (H, W) uint16 mm and masks (5, H, W) bool."""
    K = REAL275.as_matrix()
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rng = np.random.default_rng(0)
    depth, owner = np.full((height, width), np.inf), np.full((height, width), -1)
    centres = [(-0.2, 0.05, 0.75), (0.0, 0.1, 0.7), (0.18, 0.04, 0.8), (-0.05, -0.12, 0.9), (0.15, -0.13, 0.85)]
    for i, centre in enumerate(centres):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        rotation = q * np.sign(np.linalg.det(q))
        half = rng.uniform(0.03, 0.08, 3)
        origin, direction = -rotation.T @ np.asarray(centre), rays @ rotation
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - origin) / direction, (half - origin) / direction
        near, far = np.nanmax(np.minimum(t1, t2), -1), np.nanmin(np.maximum(t1, t2), -1)
        hit = (near <= far) & (near > 0) & (near < depth)
        depth[hit], owner[hit] = near[hit], i
    depth_mm = np.where(np.isfinite(depth), np.round(depth * 1000), 0).astype(np.uint16)
    return depth_mm, owner[None] == np.arange(len(centres))[:, None, None]


def measure(estimator, depth, masks, categories, repeats):
    estimator.warmup(batch_size=len(categories))
    rows = {"preprocess": [], "network": [], "assembly": [], "end-to-end": []}
    for _ in range(repeats):
        tic = time.perf_counter()
        poses = estimator.estimate(depth, "real275", masks, categories)
        rows["end-to-end"].append(time.perf_counter() - tic)
        for key in ("preprocess", "network", "assembly"):
            rows[key].append(estimator.last_timings[key])
    assert len(poses) == len(categories)
    return {k: 1000 * statistics.median(v) for k, v in rows.items()}


def measure_camera_path(estimator, depth, masks, categories, repeats, detector_repeats):
    """Median ms per frame of detector / preprocess / network through hspose.stream.predict_frame."""
    from hspose.detect import Detections
    from hspose.detect.maskrcnn import MaskRCNNDetector
    from hspose.extras import MissingExtra
    from hspose.stream import Frame, predict_frame

    color = np.zeros((*depth.shape, 3), np.uint8)
    for i, mask in enumerate(masks):
        color[mask] = (60 + 40 * i, 200 - 30 * i, 90)
    frame = Frame("bench", color, depth, REAL275.as_matrix(), 1000.0)
    detectors = {"fixed masks": lambda image: Detections(masks, categories, np.full(len(masks), 0.9))}
    name = "maskrcnn-coco"
    try:
        import torchvision  # noqa: F401
    except RuntimeError:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "detect"))
        import torchvision_cpu_shim

        torchvision_cpu_shim.install()
        name = "maskrcnn-coco*"
        print("* torchvision's compiled ops do not load here: NMS and RoIAlign run in plain PyTorch "
              "(tests/detect/torchvision_cpu_shim.py), an upper bound")
    except ImportError:
        pass
    try:
        torch.manual_seed(0)
        detectors[name] = MaskRCNNDetector(weights=None, score_threshold=0.0)
    except MissingExtra as error:
        print(f"maskrcnn-coco not measured: {error}")
    rows = {}
    for name, detector in detectors.items():
        predict_frame(frame, detector, estimator, 0)  # warm-up
        parts = {"detector": [], "preprocess": [], "network": []}
        for index in range(repeats if name == "fixed masks" else detector_repeats):
            _, _, timings = predict_frame(frame, detector, estimator, index)
            for key in parts:
                parts[key].append(timings[key])
        rows[name] = {k: 1000 * statistics.median(v) for k, v in parts.items()}
    for name, detector in detectors.items():
        if name.startswith("maskrcnn"):
            # The backbone alone (plain convolutions, no torchvision op): a lower bound of the detector.
            image = torch.from_numpy(color).permute(2, 0, 1).float() / 255
            with torch.inference_mode():
                images, _ = detector.model.transform([image])
                times = []
                for _ in range(detector_repeats):
                    tic = time.perf_counter()
                    detector.model.backbone(images.tensors)
                    times.append(time.perf_counter() - tic)
            print(f"{name} backbone alone (ResNet-50 FPN at {tuple(images.tensors.shape[-2:])}): "
                  f"{1000 * statistics.median(times):.0f} ms")
    return rows


class _CapturingBackend:
    """Passes calls through to the estimator's backend and keeps the last clouds it was given."""

    def __init__(self, inner):
        self.inner = inner
        self.pool_rate, self.min_points, self.num_points = inner.pool_rate, inner.min_points, inner.num_points
        self.points = self.category = None

    def __call__(self, points, category, keep1, keep2):
        self.points, self.category = points.copy(), category.copy()
        return self.inner(points, category, keep1, keep2)


def limit_table(model, depth, masks, categories, args) -> dict:
    """The frame, the official network alone on its clouds, the FLOPs and the GEMM bound (module docstring)."""
    estimator = PoseEstimator.from_model(model)
    capture = _CapturingBackend(estimator.backend)
    estimator.backend = capture
    estimator.warmup(batch_size=len(categories))
    estimator.estimate(depth, "real275", masks, categories)
    points, category = torch.from_numpy(capture.points), torch.from_numpy(capture.category).long()
    with torch.inference_mode():
        flops = {"hspose": count_flops(lambda: model(points, category, generator=torch.Generator().manual_seed(0)))}
    calls = {"frame": lambda: estimator.estimate(depth, "real275", masks, categories)}
    if args.official_repo:
        from official_code import symmetry_flags

        mean, sym = model.mean_size[category], symmetry_flags(model.symmetric[category])

        def official():
            with torch.no_grad():
                return args.official.infer(points, category, mean, sym)

        official()  # warm-up
        flops["official"] = count_flops(official)
        calls["official network"] = official
    times = {name: [] for name in calls}
    peaks = []
    for _ in range(args.repeats):
        for name, call in calls.items():
            tic = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - tic)
        peaks.append(gemm_peak_gflops(torch.device("cpu")))
    ms = {name: 1000 * statistics.median(values) for name, values in times.items()}
    peak = statistics.median(peaks)
    bound_ms = 1000 * flops["hspose"] / (peak * 1e9)
    print(machine_line(args.threads, torch.device("cpu")))
    print(f"preset {args.preset}, 5 objects (fixed masks), 640x480, {args.threads} threads, median of "
          f"{args.repeats} interleaved rounds; GEMM peak {peak:.0f} GFLOP/s (4096² float32 torch.mm, median "
          f"between rounds)")
    official_ms = ms.get("official network")
    print(f"{'frame, depth → poses (hspose)':<44}{ms['frame']:10.1f} ms")
    if official_ms is not None:
        print(f"{'official network alone, same 5 clouds':<44}{official_ms:10.1f} ms   "
              f"(official / frame: {official_ms / ms['frame']:.2f}x)")
    else:
        print("official network alone: not measured (no --official-repo)")
    print(f"{'hspose network FLOPs (matrix products)':<44}{flops['hspose'] / 1e9:10.2f} GFLOP")
    if "official" in flops:
        print(f"{'official network FLOPs (matrix products)':<44}{flops['official'] / 1e9:10.2f} GFLOP")
    print(f"{'GEMM-bound time (hspose FLOPs / GEMM peak)':<44}{bound_ms:10.1f} ms   "
          f"(frame / GEMM bound: {ms['frame'] / bound_ms:.2f}x)")
    print(f"load average at the end: {load_average()}")
    return dict(frame_ms=ms["frame"], official_network_ms=official_ms, hspose_flops=flops["hspose"],
                official_flops=flops.get("official"), gemm_peak_gflops=peak, gemm_bound_ms=bound_ms)


def runtime_table(model, depth, masks, categories, args):
    with tempfile.TemporaryDirectory() as tmp:
        tic = time.perf_counter()
        report = export_onnx(model, os.path.join(tmp, "model.onnx"), check_batches=(1, 5))
        export_s = time.perf_counter() - tic
        results = {"PyTorch": measure(PoseEstimator.from_model(model), depth, masks, categories, args.repeats),
                   "ONNX Runtime": measure(PoseEstimator.from_onnx(os.path.join(tmp, "model.onnx"),
                                                                  threads=args.threads),
                                           depth, masks, categories, args.repeats)}
    print(f"preset {args.preset}, 5 objects, 640x480, {args.threads} threads, median of {args.repeats}; "
          f"export {export_s:.0f} s, max |ONNX - PyTorch| {report['max_abs_diff']:.1e}")
    print(f"{'ms per frame':<14}" + "".join(f"{name:>14}" for name in results) + f"{'ORT / torch':>14}")
    for key in ("preprocess", "network", "assembly", "end-to-end"):
        a, b = results["PyTorch"][key], results["ONNX Runtime"][key]
        print(f"{key:<14}{a:14.2f}{b:14.2f}{b / a:14.2f}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="D0")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--detector-repeats", type=int, default=3, help="frames timed with Mask R-CNN")
    parser.add_argument("--camera-only", action="store_true", help="skip the PyTorch vs ONNX Runtime table")
    parser.add_argument("--official-repo", default=None,
                        help="checkout of Lynne-Zheng-Linfang/HS-Pose at 8bfc2ff: its network on the same clouds")
    parser.add_argument("--limit-only", action="store_true", help="stop after the frame-against-limits table")
    args = parser.parse_args()
    configure_process(threads=args.threads)  # as `hspose predict` does: heap retention and the thread count
    from official_code import load_pair

    try:
        model, args.official = load_pair(args.official_repo or None, args.preset, training=False)
    except (FileNotFoundError, ValueError) as error:
        parser.error(str(error))
    model = model.eval()
    depth, masks = box_scene()
    categories = ["bottle", "bowl", "camera", "can", "mug"]
    limit_table(model, depth, masks, categories, args)
    if args.limit_only:
        return
    print()
    if not args.camera_only:
        runtime_table(model, depth, masks, categories, args)
    camera = measure_camera_path(PoseEstimator.from_model(model), depth, masks, categories, args.repeats,
                                 args.detector_repeats)
    print(f"\ncamera path (hspose.stream.predict_frame, PyTorch), ms per frame, median of {args.repeats} "
          f"({args.detector_repeats} with Mask R-CNN)")
    print(f"{'detector':<14}{'detector':>12}{'preprocess':>12}{'network':>12}{'frames/s':>10}")
    for name, row in camera.items():
        total = sum(row.values())
        print(f"{name:<14}{row['detector']:12.2f}{row['preprocess']:12.2f}{row['network']:12.2f}"
              f"{1000 / total:10.2f}")


if __name__ == "__main__":
    main()
