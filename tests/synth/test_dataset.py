"""End to end on tiny datasets: the NOCS on-disk format, its truth, determinism and resuming."""

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from hspose.categories import CATEGORY_NAMES, NUM_CATEGORIES
from hspose.geometry import mug_recentring
from hspose.synth import generate_dataset

SMALL = dict(
    width=160,
    height=120,
    frames_per_scene=2,
    train_instances=1,
    test_instances=1,
    distractor_models=4,
    min_objects=4,
    max_objects=5,
    distance=(0.7, 1.3),
)
MUG = CATEGORY_NAMES.index("mug") + 1


def _files(root: Path) -> dict:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "manifest.json"
    }


@pytest.fixture(scope="module")
def exact(tmp_path_factory):
    root = tmp_path_factory.mktemp("exact")
    manifest = generate_dataset(root, 3, 3, seed=7, workers=1, noise=False, **SMALL)
    return root, manifest


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    root = tmp_path_factory.mktemp("noisy")
    manifest = generate_dataset(root, 2, 2, seed=7, workers=1, **SMALL)
    return root, manifest


def _read_frame(prefix: Path):
    color = np.asarray(Image.open(f"{prefix}_color.png"))
    depth = np.asarray(Image.open(f"{prefix}_depth.png"))
    mask = np.asarray(Image.open(f"{prefix}_mask.png"))
    coord = np.asarray(Image.open(f"{prefix}_coord.png"))[:, :, :3].astype(np.float64) / 255.0
    coord[:, :, 2] = 1.0 - coord[:, :, 2]  # the NOCS z flip
    meta = [line.split() for line in Path(f"{prefix}_meta.txt").read_text().splitlines()]
    with open(f"{prefix}_truth.pkl", "rb") as f:
        truth = pickle.load(f)
    return color, depth, mask, coord, meta, truth


def _frames(root):
    return sorted(p.with_name(p.name[:4]) for p in root.glob("Real/*/scene_*/*_truth.pkl"))


def _load_obj(path: Path):
    v, f = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            v.append([float(x) for x in line.split()[1:]])
        elif line.startswith("f "):
            f.append([int(x) - 1 for x in line.split()[1:]])
    return np.asarray(v), np.asarray(f)


def _point_triangle_distance(p, tris):
    """Brute-force distance from points (N,3) to the nearest triangle (F,3,3): the slow oracle."""
    best = np.full(len(p), np.inf)
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    for i, x in enumerate(p):
        # Closest point on each triangle by sampling its barycentric simplex densely enough for 0.1 mm.
        n = np.cross(b - a, c - a)
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-18
        d_plane = np.einsum("fi,fi->f", x - a, n)
        q = x - d_plane[:, None] * n
        # Is the projection inside the triangle? Then the plane distance is exact.
        sides = [np.einsum("fi,fi->f", np.cross(w - u, q - u), n) for u, w in ((a, b), (b, c), (c, a))]
        inside = (sides[0] >= -1e-12) & (sides[1] >= -1e-12) & (sides[2] >= -1e-12)
        dist = np.where(inside, np.abs(d_plane), np.inf)
        for u, w in ((a, b), (b, c), (c, a)):  # otherwise the nearest point is on an edge
            e = w - u
            t = np.clip(np.einsum("fi,fi->f", x - u, e) / (np.einsum("fi,fi->f", e, e) + 1e-18), 0, 1)
            dist = np.minimum(dist, np.linalg.norm(x - (u + t[:, None] * e), axis=1))
        best[i] = dist.min()
    return best


def test_layout_and_file_formats(exact):
    root, manifest = exact
    intr = json.loads((root / "intrinsics.json").read_text())
    assert set(intr) == {"fx", "fy", "cx", "cy", "width", "height"}
    assert (intr["width"], intr["height"]) == (160, 120)
    assert manifest["counts"]["train_frames"] == 3 and manifest["counts"]["frames_written"] == 6
    assert len(_frames(root)) == 6
    assert (root / "Real/train/scene_2/0000_color.png").exists()  # 2 frames per scene
    for split in ("train", "test"):
        names = sorted(p.stem for p in (root / "obj_models" / f"real_{split}").glob("*.obj"))
        assert len(names) == NUM_CATEGORIES
        for name in names:
            ext = np.loadtxt(root / "obj_models" / f"real_{split}" / f"{name}.txt")
            v, _ = _load_obj(root / "obj_models" / f"real_{split}" / f"{name}.obj")
            np.testing.assert_allclose(v.max(0) - v.min(0), ext, atol=2e-6)
            np.testing.assert_allclose(v.max(0) + v.min(0), 0, atol=2e-6)
    train_models = {p.stem for p in (root / "obj_models/real_train").glob("*.obj")}
    test_models = {p.stem for p in (root / "obj_models/real_test").glob("*.obj")}
    assert not train_models & test_models
    for prefix in _frames(root):
        color, depth, mask, coord, meta, truth = _read_frame(prefix)
        assert color.shape == (120, 160, 3) and color.dtype == np.uint8
        assert depth.dtype == np.uint16 and depth.shape == (120, 160)
        assert mask.shape == (120, 160, 3) and np.all(mask[:, :, 0] == mask[:, :, 2])
        assert depth.max() < 4000 and depth[depth > 0].min() > 150  # mm, camera 0.7-1.3 m from the table
        ids = [int(m[0]) for m in meta]
        assert ids == list(range(1, len(meta) + 1))  # line k describes instance k+1, as NOCS assumes
        assert set(np.unique(mask[:, :, 2])) <= set(ids) | {255}
        split_models = train_models if "/Real/train/" in str(prefix) else test_models
        for _inst, cls, name in meta:
            assert 0 <= int(cls) <= 6
            if int(cls):
                assert name in split_models and name.startswith(CATEGORY_NAMES[int(cls) - 1])
        n = len(truth["instance_ids"])
        assert n >= 1
        assert truth["bboxes"].dtype == np.int32 and truth["bboxes"].shape == (n, 4)
        assert truth["rotations"].dtype == np.float32 and truth["translations"].shape == (n, 3)
        for k, inst in enumerate(truth["instance_ids"]):
            pix = mask[:, :, 2] == inst
            rows, cols = np.nonzero(pix)
            assert list(truth["bboxes"][k]) == [rows.min(), cols.min(), rows.max() + 1, cols.max() + 1]
            assert (pix & (depth > 0)).sum() >= 64
            r = truth["rotations"][k].astype(np.float64)
            np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-5)
            assert np.linalg.det(r) > 0
            assert int(truth["class_ids"][k]) == int(meta[inst - 1][1])
        assert set(np.asarray(truth["handle_visibility"]).tolist()) <= {0, 1}
        if "/Real/test/" in str(prefix):
            assert truth["poses"].shape == (n, 4, 4) and np.all(truth["poses"][:, 3] == [0, 0, 0, 1])


def test_back_projection_lands_on_the_mesh_and_matches_coord_and_truth(exact):
    root, _ = exact
    intr = json.loads((root / "intrinsics.json").read_text())
    checked = 0
    for prefix in _frames(root):
        _, depth, mask, coord, meta, truth = _read_frame(prefix)
        split = "train" if "/train/" in str(prefix) else "test"
        for k, inst in enumerate(truth["instance_ids"]):
            name = truth["model_list"][k]
            vertices, faces = _load_obj(root / "obj_models" / f"real_{split}" / f"{name}.obj")
            diagonal = np.linalg.norm(np.loadtxt(root / "obj_models" / f"real_{split}" / f"{name}.txt"))
            v, u = np.nonzero((mask[:, :, 2] == inst) & (depth > 0))
            pick = np.random.default_rng(0).choice(len(v), min(40, len(v)), replace=False)
            v, u = v[pick], u[pick]
            z = depth[v, u] / 1000.0
            cam = np.stack([(u - intr["cx"]) * z / intr["fx"], (v - intr["cy"]) * z / intr["fy"], z], 1)
            rot = truth["rotations"][k].astype(np.float64)
            nocs = (cam - truth["translations"][k]) @ rot / truth["scales"][k]  # R^T (p - T) / s
            if int(truth["class_ids"][k]) == MUG:  # truth is in SPD's re-centred mug frame
                shift, scale = mug_recentring(vertices / np.linalg.norm(np.ptp(vertices, axis=0)))
                nocs = nocs / scale - shift
            local = nocs * diagonal
            # On the surface: mm depth quantisation moves a point at most 0.5 mm along its ray.
            dist = _point_triangle_distance(local, vertices[faces])
            assert dist.max() < 0.0006, (name, dist.max())
            # The coord map holds the same point in NOCS units (8-bit: 1/510 of the diagonal).
            np.testing.assert_allclose(coord[v, u] - 0.5, local / diagonal, atol=1 / 510 + 0.001 / diagonal)
            checked += 1
    assert checked >= 6


def test_masks_agree_with_depth_without_noise(exact):
    root, _ = exact
    for prefix in _frames(root):
        _, depth, mask, coord, meta, truth = _read_frame(prefix)
        objects = mask[:, :, 2] != 255
        assert np.all(depth[objects] > 0)  # every rendered object pixel has depth
        # Where the mask says object, the coord map is set; elsewhere it is zero.
        categories = np.isin(mask[:, :, 2], [int(m[0]) for m in meta if int(m[1]) > 0])
        assert np.all(coord[~categories] == [0, 0, 1])  # 0 stored, so z decodes to 1
        # The table is closer than... nothing: background beyond it has no depth and no mask.
        assert np.all(mask[:, :, 2][depth == 0] == 255)


def test_noise_model_changes_depth_but_not_masks(exact, noisy):
    root_e, _ = exact
    root_n, _ = noisy
    a = _read_frame(root_e / "Real/train/scene_1/0000")
    b = _read_frame(root_n / "Real/train/scene_1/0000")
    assert np.array_equal(a[2], b[2])  # same seed, same scene and view: identical masks
    both = (a[1] > 0) & (b[1] > 0)
    diff = a[1][both].astype(int) - b[1][both].astype(int)
    assert 0.5 < np.abs(diff).mean() < 15  # mm: noise of a few millimetres at about 1 m
    assert (b[1] == 0).sum() > (a[1] == 0).sum()  # dropouts and holes


def test_gts_and_detections_pickles(noisy):
    root, _ = noisy
    det_files = sorted((root / "segmentation_results/REAL275").glob("results_test_scene_*_*.pkl"))
    gt_files = sorted((root / "gts/real_test").glob("results_real_test_scene_*_*.pkl"))
    assert len(det_files) == len(gt_files) == 2
    for det_path, gt_path in zip(det_files, gt_files):
        scene, frame = det_path.stem.split("_")[-2:]
        with open(root / f"Real/test/scene_{scene}/{frame}_truth.pkl", "rb") as f:
            truth = pickle.load(f)
        det = pickle.load(open(det_path, "rb"))
        gts = pickle.load(open(gt_path, "rb"))
        n = det["pred_masks"].shape[2]
        assert det["pred_masks"].shape[:2] == (120, 160) and set(np.unique(det["pred_masks"])) <= {0, 1}
        classes = det["pred_class_ids"]
        assert classes.shape == (n,) and np.all((classes >= 1) & (classes <= 6))
        assert np.all((det["pred_scores"] > 0) & (det["pred_scores"] <= 1))
        assert np.all(np.diff(det["pred_scores"]) <= 0)
        assert np.all(det["pred_bboxes"].any(axis=1))  # no all-zero rows (the metric asserts this)
        np.testing.assert_array_equal(det["gt_RTs"], truth["poses"])
        np.testing.assert_array_equal(det["gt_class_ids"], truth["class_ids"])
        np.testing.assert_array_equal(det["gt_handle_visibility"], truth["handle_visibility"])
        assert np.all(det["gt_RTs"][:, 3] == [0, 0, 0, 1])
        # gts/ keep NOCS's own (not re-centred) frame: s = |extents|, so the scaled box is metric.
        s = np.cbrt(np.linalg.det(gts["gt_RTs"][:, :3, :3]))
        np.testing.assert_allclose(gts["gt_scales"] * s[:, None], truth["sizes"], rtol=1e-5)
        for k in range(len(s)):
            if truth["class_ids"][k] != MUG:
                np.testing.assert_allclose(gts["gt_RTs"][k], truth["poses"][k], atol=1e-6)


def test_same_seed_is_byte_identical_and_other_seed_differs(exact, tmp_path):
    root, _ = exact
    again = tmp_path / "again"
    generate_dataset(again, 3, 3, seed=7, workers=2, noise=False, **SMALL)  # workers do not matter
    assert _files(root) == _files(again)
    other = tmp_path / "other"
    generate_dataset(other, 1, 0, seed=8, workers=1, noise=False, **SMALL)
    a = (root / "Real/train/scene_1/0000_depth.png").read_bytes()
    assert a != (other / "Real/train/scene_1/0000_depth.png").read_bytes()
    t_a = pickle.load(open(root / "Real/train/scene_1/0000_truth.pkl", "rb"))["translations"]
    t_b = pickle.load(open(other / "Real/train/scene_1/0000_truth.pkl", "rb"))["translations"]
    assert t_a.shape != t_b.shape or not np.allclose(t_a, t_b, atol=0.01)


def test_resume_skips_finished_frames_and_redoes_unfinished(tmp_path):
    opts = dict(SMALL, noise=False)
    m1 = generate_dataset(tmp_path, 2, 1, seed=3, workers=1, **opts)
    before = _files(tmp_path)
    (tmp_path / "Real/train/scene_1/0001_truth.pkl").unlink()  # as if killed mid-frame
    (tmp_path / "Real/train/scene_1/0001_depth.png").write_bytes(b"partial")
    m2 = generate_dataset(tmp_path, 2, 1, seed=3, workers=1, **opts)
    assert m1["counts"]["frames_written"] == 3
    assert m2["counts"]["frames_written"] == 1 and m2["counts"]["frames_skipped"] == 2
    assert _files(tmp_path) == before
    with pytest.raises(ValueError, match="other settings"):
        generate_dataset(tmp_path, 2, 1, seed=4, workers=1, **opts)


def test_mug_handle_pickle_and_outlier_ratio(tmp_path):
    opts = dict(SMALL, noise=False, min_objects=6, max_objects=6)
    generate_dataset(tmp_path / "a", 2, 2, seed=5, workers=1, **opts)
    generate_dataset(tmp_path / "b", 2, 2, seed=5, workers=1, outlier_ratio=0.5, **opts)
    handle = pickle.load(open(tmp_path / "a/Real/train/mug_handle.pkl", "rb"))
    assert set(handle) == {"scene_1", "scene_1_res"}
    assert handle["scene_1"].tolist() == [0, 1] and set(handle["scene_1_res"].tolist()) <= {0.0, 1.0}
    da = pickle.load(open(tmp_path / "a/segmentation_results/REAL275/results_test_scene_1_0000.pkl", "rb"))
    db = pickle.load(open(tmp_path / "b/segmentation_results/REAL275/results_test_scene_1_0000.pkl", "rb"))
    assert db["pred_masks"].sum() > 1.2 * da["pred_masks"].sum()


def test_bad_arguments_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="unknown synth option"):
        generate_dataset(tmp_path, 1, 0, seed=0, colour="red")
    with pytest.raises(ValueError, match="intrinsics"):
        generate_dataset(tmp_path, 1, 0, seed=0, intrinsics="kinect")
    with pytest.raises(ValueError, match="min_objects"):
        generate_dataset(tmp_path, 1, 0, seed=0, min_objects=5, max_objects=2)


def test_montage_is_written_atomically_with_one_row_per_frame(exact, tmp_path):
    from hspose.fileio import file_mode
    from hspose.synth.montage import make_montage

    root, _ = exact
    out = make_montage(_frames(root)[:2], tmp_path / "sub" / "montage.png", tile_width=40)
    image = np.asarray(Image.open(out))
    assert image.shape == (2 * 30, 4 * 40, 3)  # 160x120 frames → 40x30 tiles
    assert (out.stat().st_mode & 0o777) == file_mode() and [p.name for p in out.parent.iterdir()] == ["montage.png"]


def test_a_corrupt_manifest_is_refused_by_name(tmp_path):
    (tmp_path / "manifest.json").write_text('{"seed": 1,')
    with pytest.raises(ValueError, match="manifest.json: corrupt manifest"):
        generate_dataset(tmp_path, 1, 0, seed=0, workers=1, **SMALL)
