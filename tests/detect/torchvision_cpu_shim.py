"""Test-only: run the PyPI torchvision wheel on a CPU-only torch.

The PyPI torchvision 0.28.0 wheel is built against the CUDA torch; its compiled ops (``_C.so``) do
not load against torch 2.13.0+cpu, and ``import torchvision`` then fails on the fake-kernel
registration of ``torchvision::nms``. Mask R-CNN needs only two compiled ops: ``roi_align``, for
which torchvision itself falls back to pure PyTorch when its ops are missing (run eagerly here,
without the ``torch.compile`` torchvision wraps it in), and ``nms``. This
module defines ``torchvision::nms`` (and ``qnms``, which torchvision also registers) with a plain
PyTorch greedy NMS, so that the real torchvision Mask R-CNN code runs in the tests and in
``benchmarks/bench_predict.py``. A user's machine with a matching torchvision never needs it.
"""

import torch

_LIBRARY = None


def greedy_nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """Indices of the kept x1y1x2y2 boxes, by decreasing score (torchvision's semantics: IoU > threshold
    suppresses)."""
    order = torch.argsort(scores, descending=True, stable=True)
    boxes = boxes[order].to(torch.float64)
    area = (boxes[:, 2] - boxes[:, 0]).clamp(min=0) * (boxes[:, 3] - boxes[:, 1]).clamp(min=0)
    suppressed = torch.zeros(len(boxes), dtype=torch.bool)
    keep = []
    for i in range(len(boxes)):
        if suppressed[i]:
            continue
        keep.append(i)
        lt = torch.maximum(boxes[i, :2], boxes[i + 1:, :2])
        rb = torch.minimum(boxes[i, 2:], boxes[i + 1:, 2:])
        inter = (rb - lt).clamp(min=0).prod(dim=1)
        iou = inter / (area[i] + area[i + 1:] - inter)
        suppressed[i + 1:] |= iou > iou_threshold
    return order[torch.tensor(keep, dtype=torch.int64)]


def install() -> bool:
    """Make ``import torchvision`` work when its compiled ops do not load; True if it imports."""
    global _LIBRARY
    try:
        import torchvision  # noqa: F401
        return True
    except RuntimeError:
        pass
    if _LIBRARY is None:
        _LIBRARY = torch.library.Library("torchvision", "DEF")
        _LIBRARY.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        _LIBRARY.define("qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        _LIBRARY.impl("nms", greedy_nms, "CPU")
    import sys

    import torchvision.ops.boxes

    torchvision.ops.boxes._assert_has_ops = lambda: None  # nms is now defined
    # torchvision wraps its pure roi_align in a lazy torch.compile (17 s of compiling on 2 cores): run
    # the same function eagerly
    module = sys.modules["torchvision.ops.roi_align"]  # the attribute of torchvision.ops is the function
    module._roi_align = getattr(module._roi_align, "__wrapped__", module._roi_align)
    return True
