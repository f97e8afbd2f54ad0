"""``hspose predict --realsense``: a live Intel RealSense camera (extra ``hspose[camera]``).

As ``--stream``, with the intrinsics and the depth scale read from the device, an OpenCV window
when a display is there (``--no-window`` never opens one) and ``--record DIR`` saving the frames
as a ``--stream`` folder.
"""

from __future__ import annotations

from . import options, stream

__all__ = ["check", "run"]


def check(args) -> None:
    """Every refusal of this mode, before any model is loaded."""
    from pathlib import Path

    from hspose.cli._outputs import check_writable_folder

    options.check_categories(args)
    options.check_stream_objects(args)
    if args.intrinsics or args.depth_scale is not None:
        raise ValueError("--realsense reads the intrinsics and the depth scale from the device; drop "
                         "--intrinsics / --depth-scale")
    stream.check_stream_outputs(args)
    if args.record:
        check_writable_folder(args.record, "--record")
        if any(Path(args.record).glob("*_depth.png")):
            raise ValueError(f"--record {args.record}: already holds a recording; choose a new folder")


def _display():
    """A function showing an image in an OpenCV window (False when the user closes it), or None."""
    import os

    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return None
    try:
        import cv2
    except ImportError:
        return None

    def show(image):
        cv2.imshow("hspose", image[:, :, ::-1])
        return (cv2.waitKey(1) & 0xFF) not in (ord("q"), 27)

    try:
        cv2.namedWindow("hspose")
    except cv2.error:
        return None  # a headless OpenCV build
    return show


def _recorder(folder, source):
    """Wrap a frame source so that each good frame is also saved as a --stream folder pair."""
    from pathlib import Path

    from hspose.fileio import atomic_write_json
    from hspose.stream.pipeline import write_png
    from hspose.stream.sources import Frame

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    camera_written = False
    for frame in source:
        if isinstance(frame, Frame):
            if not camera_written:
                K = frame.K
                atomic_write_json(folder / "intrinsics.json", {
                    "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": frame.depth.shape[1],
                    "height": frame.depth.shape[0], "depth_scale": frame.depth_scale})
                camera_written = True
            write_png(folder / f"{frame.name}_color.png", frame.color)
            write_png(folder / f"{frame.name}_depth.png", frame.depth)
        yield frame


def run(args, estimator, detector) -> int:
    import sys

    from hspose.stream.sources import RealSenseSource

    tracker = stream.tracker(args)
    source = RealSenseSource(width=args.size[0], height=args.size[1], max_frames=args.max_frames)
    frames = _recorder(args.record, source) if args.record else source
    show = None if args.no_window else _display()
    if show is None and not args.no_window:
        print("no display (or a headless OpenCV): writing JSON lines only", file=sys.stderr)
    return stream.predict_stream(args, frames, estimator, detector, tracker, show)
