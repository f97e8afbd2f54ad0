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

One module per mode (``frame``, ``folder``, ``stream``, ``realsense``), each with ``check(args)``
(every refusal of that mode, before any model is loaded) and ``run(args, estimator, detector)``;
``options`` holds the one set of flags and what the modes build from them, ``files`` what the two
file modes share.
"""

from __future__ import annotations

from . import folder, frame, options, realsense, stream

NAME = "predict"
HELP = "estimate 6D poses and sizes from RGB-D frames: one frame, a folder, a stream or a RealSense camera"
__all__ = ["NAME", "HELP", "add_arguments", "run"]

add_arguments = options.add_arguments


def _mode(args):
    """The mode module of the source flag given (argparse lets exactly one through)."""
    if args.realsense:
        return realsense
    if args.stream:
        return stream
    return folder if args.depth_dir is not None else frame


def run(args) -> int:
    mode = _mode(args)
    mode.check(args)
    detector, default_score = (None, 0.0)
    if args.detector:
        detector, default_score = options.build_detector(args)
    if args.min_score is None:
        args.min_score = default_score
    return mode.run(args, options.build_estimator(args), detector)
