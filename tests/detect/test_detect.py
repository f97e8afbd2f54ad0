"""The detector protocol: output checks, file detectors, callables, and the COCO → NOCS mapping."""

import pickle

import numpy as np
import pytest
import torch
from PIL import Image

from hspose.detect import (
    Detections,
    FixedDetections,
    as_detections,
    filter_detections,
    from_mask_png,
    from_pickle,
    load_detector,
)
from hspose.detect.maskrcnn import COCO_TO_NOCS, MaskRCNNDetector
from hspose.extras import MissingExtra, require

SHAPE = (40, 60)


def square_masks(count, shape=SHAPE):
    masks = np.zeros((count, *shape), bool)
    for i in range(count):
        masks[i, 5:15, 5 + 12 * i: 15 + 12 * i] = True
    return masks


def test_as_detections_accepts_a_dict_and_converts_names_to_ids():
    det = as_detections({"masks": square_masks(2).astype(np.uint8), "categories": ["mug", "bowl"],
                         "scores": [0.9, 0.3]}, SHAPE)
    assert det.masks.dtype == bool and det.categories == [5, 1] and det.names == ["mug", "bowl"]
    np.testing.assert_array_equal(det.scores, [0.9, 0.3])
    np.testing.assert_array_equal(det.ids, [0, 1])
    empty = as_detections(Detections(np.zeros((0, *SHAPE), bool), []), SHAPE)
    assert len(empty) == 0 and empty.scores.shape == (0,)


@pytest.mark.parametrize("result, message", [
    ({"masks": square_masks(1)}, "needs keys masks, categories"),
    ([1, 2], "returned list; expected hspose.detect.Detections"),
    (Detections(square_masks(1, (10, 10)), ["mug"]), r"masks must be \(M, 40, 60\)"),
    (Detections(square_masks(1).astype(np.float32) * 0.7, ["mug"]), "threshold soft masks first"),
    (Detections(square_masks(2), ["mug"]), "1 categories for 2 masks"),
    (Detections(square_masks(1), ["teapot"]), r"categories\[0\]: unknown category 'teapot'"),
    (Detections(square_masks(1), ["mug"], [1.5]), r"scores must be finite and in \[0, 1\]"),
    (Detections(square_masks(1), ["mug"], [np.nan]), r"scores must be finite"),
    (Detections(square_masks(1), ["mug"], [0.5], [[0, 0, 1]]), r"boxes must be \(1, 4\)"),
])
def test_as_detections_names_what_is_wrong(result, message):
    with pytest.raises(ValueError, match=message):
        as_detections(result, SHAPE, "my detector")


def test_filter_detections_keeps_scores_at_or_above_the_threshold():
    det = as_detections(Detections(square_masks(3), ["mug", "can", "bowl"], [0.2, 0.5, 0.9]), SHAPE)
    kept = filter_detections(det, 0.5)
    assert kept.categories == [3, 1] and kept.ids.tolist() == [1, 2]
    np.testing.assert_array_equal(kept.masks, det.masks[1:])


def test_file_detectors(tmp_path):
    ids = np.full(SHAPE, 255, np.uint8)
    masks = square_masks(2)
    ids[masks[0]], ids[masks[1]] = 7, 3
    Image.fromarray(ids).save(tmp_path / "m.png")
    det = from_mask_png(tmp_path / "m.png", ["bowl", "mug"])  # sorted ids 3, 7
    assert det.id_key == "instance_id" and det.ids.tolist() == [3, 7] and det.categories == ["bowl", "mug"]
    np.testing.assert_array_equal(det.masks, masks[::-1])
    with open(tmp_path / "d.pkl", "wb") as f:
        boxes = np.array([[5, 5, 15, 15], [5, 17, 15, 27]])
        pickle.dump({"pred_class_ids": np.array([6, 2]), "pred_scores": np.array([0.8, 0.6]),
                     "pred_masks": np.moveaxis(masks, 0, 2), "pred_bboxes": boxes}, f)
    det = from_pickle(tmp_path / "d.pkl")
    assert det.categories == [5, 1] and det.id_key == "detection"  # 1-based NOCS ids → 0-based
    fixed = FixedDetections(det, "d.pkl")
    assert fixed(np.zeros((*SHAPE, 3), np.uint8)) is det
    with pytest.raises(ValueError, match=r"d.pkl: masks are \(40, 60\), the image \(10, 10\)"):
        fixed(np.zeros((10, 10, 3), np.uint8))


def test_load_detector_from_a_module_a_file_and_a_class(tmp_path, monkeypatch):
    (tmp_path / "my_detectors.py").write_text(
        "import numpy as np\n"
        "def one(color):\n"
        "    return {'masks': np.ones((1, *color.shape[:2]), bool), 'categories': ['can']}\n"
        "class Counting:\n"
        "    def __init__(self):\n"
        "        self.calls = 0\n"
        "    def __call__(self, color):\n"
        "        self.calls += 1\n"
        "        return one(color)\n"
        "NOT_CALLABLE = 3\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    color = np.zeros((*SHAPE, 3), np.uint8)
    assert load_detector("my_detectors:one")(color)["categories"] == ["can"]
    counting = load_detector(f"{tmp_path / 'my_detectors.py'}:Counting")
    counting(color)
    assert counting.calls == 1
    for spec, message in [("nodetector", "expected 'maskrcnn-coco', 'module:callable'"),
                          ("no_such_module_xyz:f", "cannot import 'no_such_module_xyz'"),
                          ("my_detectors:missing", "has no attribute 'missing'"),
                          ("my_detectors:NOT_CALLABLE", "is not callable")]:
        with pytest.raises(ValueError, match=message):
            load_detector(spec)
    with pytest.raises(FileNotFoundError, match="file not found"):
        load_detector(f"{tmp_path / 'nope.py'}:one")


# torchvision's COCO label indices of the classes that matter here (and two that must be ignored).
COCO_LABELS = {"person": 1, "bottle": 44, "cup": 47, "bowl": 51, "laptop": 73, "tv": 72}
COCO_LABELS_OF_NOCS = [COCO_LABELS[name] for name in ("bottle", "cup", "bowl", "laptop")]


def coco_names():
    names = ["N/A"] * 91
    for name, label in COCO_LABELS.items():
        names[label] = name
    return names


class FakeMaskRCNN(torch.nn.Module):
    """torchvision's detection interface: a list of (3, H, W) images → a list of output dicts."""

    def __init__(self, labels, scores):
        super().__init__()
        self.labels, self.scores = labels, scores
        self.seen = []

    def forward(self, images):
        image = images[0]
        self.seen.append(image)
        h, w = image.shape[1:]
        count = len(self.labels)
        masks = torch.zeros(count, 1, h, w)
        boxes = torch.zeros(count, 4)
        for i in range(count):
            masks[i, 0, 4:12, 3 + 5 * i: 7 + 5 * i] = 0.8
            masks[i, 0, 12, 3 + 5 * i] = 0.3  # below the mask threshold
            boxes[i] = torch.tensor([3 + 5 * i, 4, 7 + 5 * i, 12])  # x1, y1, x2, y2
        return [{"boxes": boxes, "labels": torch.tensor(self.labels), "scores": torch.tensor(self.scores),
                 "masks": masks}]


def test_maskrcnn_maps_coco_to_nocs_and_thresholds_scores():
    labels = [COCO_LABELS[n] for n in ("cup", "person", "bottle", "laptop", "bowl", "tv", "cup")]
    scores = [0.95, 0.99, 0.7, 0.49, 0.5, 0.9, 0.2]
    model = FakeMaskRCNN(labels, scores)
    detector = MaskRCNNDetector(model=model, coco_names=coco_names(), score_threshold=0.5)
    color = np.random.default_rng(0).integers(0, 256, size=(20, 40, 3), dtype=np.uint8)
    det = detector(color)
    # person and tv are not NOCS classes; laptop 0.49 and cup 0.2 fall below 0.5
    assert det.categories == ["mug", "bottle", "bowl"]
    assert det.extra["coco_labels"] == ["cup", "bottle", "bowl"]
    np.testing.assert_allclose(det.scores, [0.95, 0.7, 0.5], rtol=1e-6)
    kept = [0, 2, 4]
    for row, i in enumerate(kept):
        expected = np.zeros((20, 40), bool)
        expected[4:12, 3 + 5 * i: 7 + 5 * i] = True
        np.testing.assert_array_equal(det.masks[row], expected)
        assert det.boxes[row].tolist() == [4, 3 + 5 * i, 12, 7 + 5 * i]  # y1, x1, y2, x2
    image = model.seen[0]
    assert image.shape == (3, 20, 40) and image.dtype == torch.float32
    np.testing.assert_allclose(image.permute(1, 2, 0).numpy() * 255, color, atol=1e-4)
    assert COCO_TO_NOCS == {"bottle": "bottle", "bowl": "bowl", "cup": "mug", "laptop": "laptop"}
    nothing = MaskRCNNDetector(model=FakeMaskRCNN([1], [0.9]), coco_names=coco_names())(color)
    assert len(nothing) == 0 and nothing.masks.shape == (0, 20, 40)
    with pytest.raises(ValueError, match=r"needs an \(H, W, 3\) uint8 RGB image"):
        detector(color[:, :, 0])
    with pytest.raises(ValueError, match="lack"):
        MaskRCNNDetector(model=model, coco_names=["N/A"] * 91)


def test_torchvision_maskrcnn_builds_and_runs_without_download():
    import torchvision_cpu_shim

    # torchvision is a dev dependency: a missing or broken one fails here rather than skipping.
    torchvision_cpu_shim.install()  # the PyPI wheel's compiled ops do not load on torch+cpu
    require("torchvision", "detect", "the maskrcnn-coco detector")
    torch.manual_seed(0)
    detector = MaskRCNNDetector(weights=None, score_threshold=0.0)
    model = detector.model
    model.transform.min_size, model.transform.max_size = (96,), 128  # small and fast
    model.rpn._pre_nms_top_n["testing"], model.rpn._post_nms_top_n["testing"] = 100, 30
    model.roi_heads.score_thresh, model.roi_heads.detections_per_img = 0.0, 12
    # random weights favour arbitrary classes: make every proposal score the four NOCS classes and
    # "person" alike, so that the few detections kept hold classes to map and a class to drop
    with torch.no_grad():
        model.roi_heads.box_predictor.cls_score.weight.zero_()
        model.roi_heads.box_predictor.cls_score.bias.zero_()
        model.roi_heads.box_predictor.cls_score.bias[[1, *COCO_LABELS_OF_NOCS]] = 3.0
    color = np.random.default_rng(1).integers(0, 256, size=(72, 96, 3), dtype=np.uint8)
    det = as_detections(detector(color), color.shape[:2])
    image = torch.from_numpy(color).permute(2, 0, 1).float() / 255
    with torch.inference_mode():
        raw = detector.model([image])[0]
    labels, scores = raw["labels"].numpy(), raw["scores"].numpy()
    assert (labels == 1).any()  # a person was detected, and must be dropped
    nocs = {44: "bottle", 47: "mug", 51: "bowl", 73: "laptop"}
    kept = [i for i, label in enumerate(labels) if label in nocs]
    assert len(kept) > 0 and det.names == [nocs[labels[i]] for i in kept]
    np.testing.assert_allclose(det.scores, scores[kept], rtol=1e-6)
    np.testing.assert_array_equal(det.masks, raw["masks"][kept, 0].numpy() >= 0.5)


def test_missing_extra_names_the_install_command():
    with pytest.raises(MissingExtra, match=r"pip install 'hspose\[camera\]'"):
        require("hspose_no_such_package_xyz", "camera", "the test")


def test_the_shims_nms_matches_a_brute_force_reference():
    from torchvision_cpu_shim import greedy_nms

    def reference(boxes, scores, threshold):
        def iou(a, b):
            w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
            h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
            union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - w * h
            return w * h / union
        keep = []
        for i in sorted(range(len(boxes)), key=lambda i: -scores[i]):
            if all(iou(boxes[i], boxes[j]) <= threshold for j in keep):
                keep.append(i)
        return keep

    rng = np.random.default_rng(0)
    for threshold in (0.3, 0.5, 0.7):
        corner = rng.uniform(0, 50, size=(60, 2))
        boxes = np.concatenate([corner, corner + rng.uniform(5, 30, size=(60, 2))], axis=1)
        scores = rng.permutation(60) / 60.0  # distinct scores: one valid order
        got = greedy_nms(torch.from_numpy(boxes), torch.from_numpy(scores), threshold).tolist()
        assert got == reference(boxes.tolist(), scores.tolist(), threshold)
