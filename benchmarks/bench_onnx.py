"""How closely the exported ONNX graph follows PyTorch, and how much the pooling keep-sets matter.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/bench_onnx.py [--presets A0 D0 E0] [--draws 8]

1. For each preset, a full-size untrained network (seed 0) goes through ``export_onnx`` (its own
   1e-4 check included); the worst |ONNX − PyTorch| over rotation, translation and size is then
   printed per cloud type, batch 1 and 8, keep-sets of two seeds: object-like random clouds
   (``hspose.export.random_clouds``) and tiled mm-grid clouds with exact duplicates
   (``hspose.export.tiled_quantised_clouds``). PyTorch runs its operator path (the one traced,
   as the export check does), and then its default native CPU kernels ("vs native").
2. Keep-set sensitivity, in PyTorch: the same batch of 8 random clouds pooled with ``--draws``
   random keep-sets against the fixed default an exported graph stores; the rotation (degrees) and
   translation (mm) moves, median and max over draws and objects.

Weights are random, so part 2 says how much an untrained network's output depends on the
keep-sets; the synthetic study (docs/results-synthetic.md, "Fixed pooling keep-sets") has the
same comparison on trained networks through the NOCS metric.
"""

import argparse
import os
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from hspose import HSPose, HSPoseConfig  # noqa: E402
from hspose.export import ONNX_OUTPUTS, compare_onnx, export_onnx, random_clouds, tiled_quantised_clouds  # noqa: E402
from hspose.geometry.rotation import rotation_angle_deg  # noqa: E402
from hspose.inference import default_keep_sets, draw_keep_sets  # noqa: E402
from hspose.seeding import frame_generator  # noqa: E402


def full_size(preset):
    torch.manual_seed(0)
    return HSPose(HSPoseConfig.preset(preset)).eval()


def onnx_differences(model, folder):
    """{cloud type: worst |ONNX − PyTorch|} over batch 1 and 8 and keep-set seeds 0 and 1."""
    import onnxruntime

    path = Path(folder) / "model.onnx"
    report = export_onnx(model, path, check_batches=(1, 8))
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    clouds = {"random": [random_clouds(b, seed=100 + b) for b in (1, 8)],
              "tiled mm-grid": [tiled_quantised_clouds(b, seed=b) for b in (1, 8)]}
    worst = {"export check": report["max_abs_diff"]}
    for name, cases in clouds.items():
        for use_native in (False, True):
            worst[name + (" vs native" if use_native else "")] = max(
                max(compare_onnx(session, model, points, category, seed=seed, use_native=use_native).values())
                for points, category in cases for seed in (0, 1))
    return worst


def keep_set_moves(model, draws):
    """(rotation degrees, translation mm) of every object and draw against the default keep-sets."""
    points, category = (torch.from_numpy(a) for a in random_clouds(8, seed=42))
    rate = model.config.pool_rate

    def poses(keep1, keep2):
        with torch.inference_mode():
            out = model(points, category, neighbors={"pool1_keep": keep1, "pool2_keep": keep2})
        return out.rotation, out.translation

    rotation, translation = poses(*default_keep_sets(points.shape[1], rate))
    angles, shifts = [], []
    for draw in range(draws):
        r, t = poses(*draw_keep_sets(frame_generator(1000 + draw), points.shape[1], rate))
        angles.append(rotation_angle_deg(rotation.double(), r.double()))
        shifts.append(1000 * (translation - t).norm(dim=-1))
    return torch.cat(angles).numpy(), torch.cat(shifts).numpy()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["A0", "D0", "E0"])
    parser.add_argument("--draws", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"outputs compared: {', '.join(ONNX_OUTPUTS)}; full-size untrained networks, seed 0")
    columns = ("export check", "random", "random vs native", "tiled mm-grid", "tiled mm-grid vs native")
    print(f"{'preset':<7}" + "".join(f"{c:>{len(c) + 3}}" for c in columns)
          + f"{'rot. median/max (deg)':>24}{'trans. median/max (mm)':>25}")
    for preset in args.presets:
        model = full_size(preset)
        with tempfile.TemporaryDirectory() as folder:
            worst = onnx_differences(model, folder)
        angles, shifts = keep_set_moves(model, args.draws)
        print(f"{preset:<7}" + "".join(f"{worst[c]:>{len(c) + 3}.2g}" for c in columns)
              + f"{np.median(angles):>14.3f} / {angles.max():<7.3f}{np.median(shifts):>14.3f} / {shifts.max():<7.3f}",
              flush=True)


if __name__ == "__main__":
    main()
