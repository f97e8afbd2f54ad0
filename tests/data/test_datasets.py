import pickle
import shutil

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from hspose.categories import mean_size_table
from hspose.data.datasets import EvalDataset, MixedDataset, MixedSourceSampler, PoseDataset, synthetic_dataset


def test_training_sample_fields_and_units(prepared_tree):
    root, truth, _ = prepared_tree
    ds = PoseDataset(root, "Real", "train", seed=3)
    assert len(ds) == 5  # honest (frame, instance) index: 3 + 2 instances
    for item in range(len(ds)):
        s = ds.sample(item)
        assert s.points.shape == (1028, 3) and s.points.dtype == torch.float32
        cat = int(s.category)
        frame = ds.frames[ds.index.frame[item]]
        inst = int(ds.index.instance_id[item])
        _, model, scale, R, T = next(o for o in truth[frame] if o[0] == inst)
        assert cat == model.class_id - 1
        # Full extents in metres: the model's metric box (sampled surface points, so within 2 %).
        assert np.allclose(s.size.numpy(), model.extents, rtol=0.02)
        assert np.allclose(s.mean_size.numpy(), mean_size_table("real")[cat])
        assert s.model_points.shape == (1024, 3)
        assert np.allclose(np.ptp(s.model_points.numpy(), axis=0), s.size.numpy(), atol=1e-6)
        # Observed points lie on the object: in the label's object frame, inside the box (+ noise margin).
        local = (s.points - s.translation) @ s.rotation
        # (The mug frame is re-centred on the body axis, so use the model points' box, not ±size/2.)
        lo, hi = s.model_points.amin(0), s.model_points.amax(0)
        inside = ((local >= lo - 0.005) & (local <= hi + 0.005)).all(1)
        assert inside.float().mean() > 0.99  # the mask-noise band may add a neighbour's edge pixel
        if cat == 5:
            expected = [0, 1, 0, 0] if frame.endswith("0000") else [1, 0, 0, 0]
            assert s.symmetry.tolist() == expected  # handle visibility folded in


def test_samples_are_pure_functions_of_seed_and_index(prepared_tree):
    root = prepared_tree[0]
    a, b = PoseDataset(root, "Real", "train", seed=1), PoseDataset(root, "Real", "train", seed=1)
    for index in (0, 4, 7, 123):
        assert all(torch.equal(x, y) for x, y in zip(a[index], b[index]))
    assert not torch.equal(a[0].points, a[len(a)].points)  # same item, next draw: new randomness
    c = PoseDataset(root, "Real", "train", seed=2)
    assert not torch.equal(a[0].points, c[0].points)


def test_loader_with_workers_equals_single_process(prepared_tree):
    root = prepared_tree[0]
    ds = PoseDataset(root, "Real", "train", seed=5)
    sampler = MixedSourceSampler([len(ds)], [1.0], num_samples=8, seed=9)
    serial = [ds[i] for i in sampler]
    batches = list(DataLoader(ds, batch_size=4, sampler=sampler, num_workers=2))
    points = torch.cat([b.points for b in batches])
    assert torch.equal(points, torch.stack([s.points for s in serial]))


def test_mixed_sampler_proportions_determinism_and_resume(prepared_tree):
    sampler = MixedSourceSampler([30, 10], (0.75, 0.25), num_samples=4000, seed=4)
    indices = np.array(list(sampler))
    items = indices % 40
    assert abs((items < 30).mean() - 0.75) < 0.03
    assert np.array_equal(indices, np.array(list(MixedSourceSampler([30, 10], num_samples=4000, seed=4))))
    resumed = list(MixedSourceSampler([30, 10], num_samples=4000, seed=4, start=1234))
    assert np.array_equal(resumed, indices[1234:]) and len(resumed) == 4000 - 1234
    with pytest.raises(ValueError, match="no items"):
        MixedSourceSampler([0, 10], num_samples=5)
    root = prepared_tree[0]
    camera = PoseDataset(root, "CAMERA", "train", mean_size_source="real")
    real = PoseDataset(root, "Real", "train")
    mixed = MixedDataset([camera, real])
    assert len(mixed) == len(camera) + len(real)
    s = mixed[0]
    assert int(s.category) == 3 and s.symmetry.tolist() == [1, 1, 1, 1]  # CAMERA keeps symmetry (bug 2 fixed)
    assert torch.equal(mixed[len(mixed) + 1].points, real.sample(0, 1).points)


def test_synthetic_dataset_is_the_real_layout(prepared_tree):
    assert len(synthetic_dataset(prepared_tree[0])) == 5


def test_instances_without_enough_depth_excluded_at_index_time(prepared_tree, tmp_path):
    root = tmp_path / "t"
    shutil.copytree(prepared_tree[0], root)
    path = root / "Real" / "train" / "scene_1" / "0001_label.pkl"
    label = pickle.loads(path.read_bytes())
    label["depth_pixels"][0] = 10
    path.write_bytes(pickle.dumps(label))
    ds = PoseDataset(root, "Real", "train")
    assert len(ds) == 4 and "pixels with depth" in ds.excluded[0][2]


def test_wrong_root_names_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        PoseDataset(tmp_path / "nowhere")
    (tmp_path / "x").mkdir()
    with pytest.raises(FileNotFoundError, match="Real"):
        EvalDataset(tmp_path / "x", use_gt_masks=True)


def test_eval_from_gt_masks(prepared_tree):
    root, truth, _ = prepared_tree
    ds = EvalDataset(root, "real_test", use_gt_masks=True, seed=7)
    frame = ds[0]
    assert frame.points.shape == (2, 1028, 3) and frame.skipped == []
    assert frame.gt_class_ids.tolist() == [1, 6] and frame.gt_RTs.shape == (2, 4, 4)
    assert frame.symmetry[1].tolist() == [0, 1, 0, 0]  # mug at evaluation: handle assumed visible
    assert torch.equal(frame.points, ds[0].points)


def test_eval_from_detections_reports_skips_and_keeps_frame(prepared_tree, tmp_path):
    root = prepared_tree[0]
    from hspose.data.nocs import read_mask
    from hspose.geometry.image_boxes import bbox_from_mask

    ids = read_mask(root / "Real" / "test" / "scene_1" / "0000_mask.png")
    masks = np.stack([ids == 1, ids == 2, np.zeros_like(ids, dtype=bool)], -1).astype(np.uint8)
    masks[0:3, 0:3, 2] = 1  # a detection on background: no depth
    det = {
        "pred_class_ids": np.array([1, 6, 3]),
        "pred_scores": np.array([0.9, 0.8, 0.1]),
        "pred_bboxes": np.stack([bbox_from_mask(masks[..., k] > 0) for k in range(3)]),
        "pred_masks": masks,
        "gt_class_ids": np.array([1, 6]),
        "gt_RTs": np.stack([np.eye(4)] * 2),
        "gt_scales": np.ones((2, 3)),
        "gt_handle_visibility": np.array([1, 0]),
    }
    folder = tmp_path / "seg" / "REAL275"
    folder.mkdir(parents=True)
    (folder / "results_test_scene_1_0000.pkl").write_bytes(pickle.dumps(det))
    frame = EvalDataset(root, "real_test", detections_dir=tmp_path / "seg", seed=0)[0]
    assert frame.kept.tolist() == [0, 1] and frame.skipped[0][0] == 2 and "depth" in frame.skipped[0][1]
    assert frame.pred_class_ids.tolist() == [1, 6, 3] and frame.gt_handle_visibility.tolist() == [1, 0]
    assert frame.category.tolist() == [0, 5]
    with pytest.raises(ValueError, match="exactly one"):
        EvalDataset(root, "real_test")


def test_camera_composed_depth(prepared_tree, tmp_path):
    from PIL import Image

    from hspose.data.images import load_depth
    from hspose.nocs_layout import depth_image_path

    root = tmp_path / "t"
    shutil.copytree(prepared_tree[0], root)
    plain = PoseDataset(root, "CAMERA", "train", seed=5, mask_noise_p=0.0).sample(0)
    with pytest.raises(FileNotFoundError, match="composed CAMERA depth not found: .*0000_composed.png"):
        PoseDataset(root, "CAMERA", "train", seed=5, camera_depth="composed").sample(0)
    with pytest.raises(ValueError, match="camera_depth must be one of"):
        PoseDataset(root, "CAMERA", "train", camera_depth="full")
    # The composed image: the same objects over a background 1.5 m away (uint16 mm, one channel).
    depth = load_depth(root / "CAMERA" / "train" / "00000" / "0000_depth.png")
    composed = np.where(depth > 0, depth, 1500).astype(np.uint16)
    target = root / "camera_full_depths" / "train" / "00000" / "0000_composed.png"
    target.parent.mkdir(parents=True)
    Image.fromarray(composed).save(target)
    assert depth_image_path(root, "CAMERA", "train/00000/0000", "composed") == target
    real_path = root / "Real" / "train/scene_1/0000_depth.png"
    assert depth_image_path(root, "Real", "train/scene_1/0000", "composed") == real_path
    (root / "CAMERA" / "train" / "00000" / "0000_depth.png").unlink()  # proves the composed file is the one read
    composed_ds = PoseDataset(root, "CAMERA", "train", seed=5, camera_depth="composed", mask_noise_p=0.0)
    # Inside the object's mask both images hold the same depth, so the samples agree exactly ...
    assert torch.equal(composed_ds.sample(0).points, plain.points)
    # ... but the training mask noise dilates onto the background, which only the composed depth has.
    noisy = PoseDataset(root, "CAMERA", "train", seed=5, camera_depth="composed", mask_noise_p=1.0)
    assert max(float(noisy.sample(0, draw).points[:, 2].max()) for draw in range(4)) > 1.45


def _index(ds):
    return ds.index.arrays()


def test_index_cache_round_trip_and_invalidation(prepared_tree, tmp_path, monkeypatch, caplog):
    import hspose.data.index as index_module

    root = tmp_path / "t"
    shutil.copytree(prepared_tree[0], root)
    label = root / "Real" / "train" / "scene_1" / "0001_label.pkl"
    first = PoseDataset(root, "Real", "train")
    caches = list((root / index_module.INDEX_CACHE_DIR).glob("Real_train_*.npz"))
    assert len(caches) == 1
    fresh = PoseDataset(root, "Real", "train", index_cache=False)
    assert all(np.array_equal(a, b) and a.dtype == b.dtype for a, b in zip(_index(first).values(),
                                                                           _index(fresh).values()))

    def no_labels(path):
        raise AssertionError(f"label read although the index is cached: {path}")

    with monkeypatch.context() as m:
        m.setattr(index_module, "read_label", no_labels)
        cached = PoseDataset(root, "Real", "train")
    assert all(np.array_equal(a, b) and a.dtype == b.dtype for a, b in zip(_index(cached).values(),
                                                                           _index(fresh).values()))
    assert cached.model_names == fresh.model_names and torch.equal(cached.sample(2).points, fresh.sample(2).points)

    # A changed label gets a new fingerprint: rebuilt, the superseded cache removed.
    data = pickle.loads(label.read_bytes())
    data["depth_pixels"][0] = 10
    label.write_bytes(pickle.dumps(data))
    changed = PoseDataset(root, "Real", "train")
    assert len(changed) == len(fresh) - 1 and len(changed.excluded) == len(fresh.excluded) + 1
    now = list((root / index_module.INDEX_CACHE_DIR).glob("Real_train_*.npz"))
    assert len(now) == 1 and now != caches

    # A corrupt cache is rebuilt (and says so), never trusted.
    now[0].write_bytes(b"not an npz")
    with caplog.at_level("WARNING", logger="hspose"):
        rebuilt = PoseDataset(root, "Real", "train")
    assert "ignoring unreadable index cache" in caplog.text
    assert np.array_equal(rebuilt.index.frame, changed.index.frame)

    # A read-only dataset still indexes, it only warns.
    shutil.rmtree(root / index_module.INDEX_CACHE_DIR)

    def refuse(*args, **kwargs):
        raise PermissionError("read-only file system")

    with monkeypatch.context() as m, caplog.at_level("WARNING", logger="hspose"):
        m.setattr(index_module, "atomic_write_bytes", refuse)
        assert len(PoseDataset(root, "Real", "train")) == len(changed)
    assert "could not write the index cache" in caplog.text
    cache_dir = root / index_module.INDEX_CACHE_DIR
    assert not cache_dir.exists() or not any(cache_dir.iterdir())

    # An option that shapes the index is part of the fingerprint.
    PoseDataset(root, "Real", "train")
    before = {p.name for p in (root / index_module.INDEX_CACHE_DIR).glob("Real_train_*.npz")}
    PoseDataset(root, "Real", "train", min_points=51)
    after = {p.name for p in (root / index_module.INDEX_CACHE_DIR).glob("Real_train_*.npz")}
    assert len(before) == len(after) == 1 and before != after
