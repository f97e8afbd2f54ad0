"""Data pipeline throughput: ``prepare`` frames/s and training samples/s from a 2-worker DataLoader.

Writes a small synthetic REAL275-layout tree with ``hspose.synth`` (or uses ``--root``), then:
  1. prepare (model pickles timed separately from the frames), 2 workers;
  2. training samples/s from ``DataLoader(PoseDataset, batch_size=16, num_workers=2)``;
  3. evaluation preprocessing (``frame_object_points``) ms per frame;
  4. label accuracy against the generator's truth.
Run: ``OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/bench_data.py``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-frames", type=int, default=60)
    parser.add_argument("--test-frames", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batches", type=int, default=30)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from hspose import safe_pickle
    from hspose.categories import MUG_ID, from_nocs_class_id
    from hspose.data.camera import load_depth
    from hspose.data.datasets import MixedSourceSampler, PoseDataset
    from hspose.data.nocs import read_detections, read_label, read_list
    from hspose.data.prepare import prepare, prepare_models
    from hspose.data.preprocess import frame_object_points
    from hspose.synth import generate_dataset

    root = Path(tempfile.mkdtemp()) / "synth"
    t0 = time.perf_counter()
    generate_dataset(root, args.train_frames, args.test_frames, seed=0, workers=args.workers)
    print(
        f"synthetic tree: {args.train_frames}+{args.test_frames} frames in {time.perf_counter() - t0:.1f} s"
    )

    t0 = time.perf_counter()
    prepare_models(root, workers=args.workers, progress=False)
    t_models = time.perf_counter() - t0
    t0 = time.perf_counter()
    manifest = prepare(root, workers=args.workers, progress=False)
    t_frames = time.perf_counter() - t0
    n_frames = args.train_frames + args.test_frames
    print(
        f"prepare: model pickles {t_models:.2f} s; {n_frames} frames in {t_frames:.2f} s = "
        f"{n_frames / t_frames:.1f} frames/s ({args.workers} workers)"
    )
    print(
        f"  dropped frames {len(manifest['frames_dropped'])}, "
        f"instances {len(manifest['instances_dropped'])}; "
        f"handle checks {manifest['handle_visibility']}"
    )

    rot, trans, scale, handle = [], [], [], []
    for split in ("train", "test"):
        for rel in read_list(root / "Real" / f"{split}_list.txt"):
            truth = safe_pickle.load_path(root / "Real" / f"{rel}_truth.pkl")
            label = read_label(root / "Real" / f"{rel}_label.pkl")
            ids = label["instance_ids"].tolist()
            for i, inst in enumerate(truth["instance_ids"]):
                if inst not in ids:
                    continue
                j = ids.index(inst)
                R0, R1 = (
                    np.asarray(truth["rotations"][i], np.float64),
                    label["rotations"][j].astype(np.float64),
                )
                rot.append(np.degrees(np.arccos(np.clip((np.trace(R0.T @ R1) - 1) / 2, -1, 1))))
                trans.append(1000 * np.linalg.norm(label["translations"][j] - truth["translations"][i]))
                scale.append(100 * abs(label["scales"][j] / truth["scales"][i] - 1))
                if from_nocs_class_id(truth["class_ids"][i]) == MUG_ID:
                    handle.append(int(label["handle_visibility"][j]) == int(truth["handle_visibility"][i]))
    print(
        f"labels vs truth over {len(rot)} instances: rotation max {max(rot):.3f} deg, translation max "
        f"{max(trans):.2f} mm, scale max {max(scale):.3f} %; mug handle agreement {np.mean(handle):.3f} "
        f"({sum(handle)}/{len(handle)})"
    )

    ds = PoseDataset(root, "Real", "train", seed=0)
    sampler = MixedSourceSampler([len(ds)], [1.0], num_samples=16 * (args.batches + 2), seed=0)
    loader = torch.utils.data.DataLoader(
        ds, batch_size=16, sampler=sampler, num_workers=2, persistent_workers=False
    )
    iterator = iter(loader)
    next(iterator), next(iterator)  # worker start-up excluded
    t0 = time.perf_counter()
    count = sum(len(batch.points) for batch in iterator)
    dt = time.perf_counter() - t0
    print(
        f"training loader: {count / dt:.1f} samples/s (2 workers, batch 16) = "
        f"{dt / (count / 16) * 1000:.0f} ms/batch"
    )

    times, objects = [], []
    from hspose.data.camera import intrinsics_for

    K = intrinsics_for(root, "Real")
    rng = np.random.default_rng(0)
    for rel in read_list(root / "Real" / "test_list.txt"):
        scene, frame = rel.split("/")[1:]
        det = read_detections(root / "segmentation_results" / "REAL275" / f"results_test_{scene}_{frame}.pkl")
        depth = load_depth(root / "Real" / f"{rel}_depth.png")
        t0 = time.perf_counter()
        frame_object_points(depth, K, det["pred_masks"], det["pred_bboxes"], 1028, rng)
        times.append(time.perf_counter() - t0)
        objects.append(len(det["pred_class_ids"]))
    print(
        f"evaluation preprocessing: {1000 * np.median(times):.2f} ms/frame median, "
        f"{1000 * np.sum(times) / np.sum(objects):.2f} ms/object ({np.mean(objects):.1f} detections/frame)"
    )


if __name__ == "__main__":
    main()
