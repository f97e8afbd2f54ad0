"""PNG encoding of synth frames: hspose's own encoder against Pillow and OpenCV, interleaved.

Usage: .venv/bin/python benchmarks/bench_png.py [--frames 6] [--repeat 5]
(OpenCV is measured when ``cv2`` imports: ``pip install opencv-python-headless``.)

Renders ``--frames`` frames of ``hspose synth`` (640x480, 5 objects, half train, half test), then
encodes each image kind (colour uint8 RGB, depth uint16 grey, mask, coord) with every encoder in
turn, round-robin, ``--repeat`` times, so that all encoders see the same machine load. Every
encoder gets the zlib level ``hspose synth`` uses (``--level``, default the SynthOptions default)
and, where the library exposes it, the same row filter and zlib strategy as hspose's style for
that image (``writer.PNG_STYLES``); the libraries' own defaults are measured too. Prints the
median ms per image and per frame (all four images), the ratio to hspose's encoder, the bytes
written, and whether ``hspose.data.camera.read_png`` decodes every file to the original array.
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import time
import zlib

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

STRATEGY_NAMES = {zlib.Z_HUFFMAN_ONLY: "HUFFMAN_ONLY", zlib.Z_DEFAULT_STRATEGY: "DEFAULT", zlib.Z_RLE: "RLE"}


def _frames(count: int) -> list[dict]:
    from hspose.synth.generate import FrameMaker, SynthOptions, _pools
    from hspose.synth.scene import INTRINSICS

    options = SynthOptions(min_objects=5, max_objects=5)
    pools = _pools(0, options.train_instances, options.test_instances, options.distractor_models)
    maker = FrameMaker("unused", 0, INTRINSICS["real"], options, pools)
    splits = ["train", "test"] * count
    return [maker.render_frame(split, index // 2) for index, split in enumerate(splits[:count])]


def _encoders(level: int) -> dict:
    from PIL import Image

    from hspose.synth import writer

    def ours(array, style):
        return writer.png_bytes(array, level, style)

    def pillow_default(array, style):
        buffer = io.BytesIO()
        Image.fromarray(array).save(buffer, "PNG")
        return buffer.getvalue()

    def pillow(array, style):
        # Pillow exposes the zlib level and strategy (``compress_type``), not the row filter.
        buffer = io.BytesIO()
        Image.fromarray(array).save(buffer, "PNG", compress_level=level, compress_type=writer.PNG_STYLES[style][1])
        return buffer.getvalue()

    encoders = {"hspose": ours, "pillow(level,strategy)": pillow, "pillow(default)": pillow_default}
    try:
        import cv2
    except ImportError:
        return encoders
    filters = {writer.FILTER_SUB: cv2.IMWRITE_PNG_FILTER_SUB, writer.FILTER_UP: cv2.IMWRITE_PNG_FILTER_UP}
    strategies = {
        zlib.Z_HUFFMAN_ONLY: cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
        zlib.Z_DEFAULT_STRATEGY: cv2.IMWRITE_PNG_STRATEGY_DEFAULT,
        zlib.Z_RLE: cv2.IMWRITE_PNG_STRATEGY_RLE,
    }

    def bgr(array):
        return cv2.cvtColor(array, cv2.COLOR_RGB2BGR) if array.ndim == 3 else array

    def opencv(array, style):
        kind, strategy = writer.PNG_STYLES[style]
        params = [cv2.IMWRITE_PNG_COMPRESSION, level, cv2.IMWRITE_PNG_STRATEGY, strategies[strategy],
                  cv2.IMWRITE_PNG_FILTER, filters[kind]]
        ok, data = cv2.imencode(".png", bgr(array), params)
        assert ok
        return data.tobytes()

    def opencv_default(array, style):
        ok, data = cv2.imencode(".png", bgr(array))
        assert ok
        return data.tobytes()

    encoders["opencv(level,filter,strategy)"] = opencv
    encoders["opencv(default)"] = opencv_default
    return encoders


def main() -> None:
    from PIL import Image

    from hspose.synth.generate import _IMAGE_STYLES, SynthOptions

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--level", type=int, default=SynthOptions.png_compression)
    args = parser.parse_args()
    frames = _frames(args.frames)
    encoders = _encoders(args.level)
    times = {(name, kind): [] for name in encoders for kind in _IMAGE_STYLES}
    sizes = {(name, kind): 0 for name in encoders for kind in _IMAGE_STYLES}
    identical = {name: True for name in encoders}
    for repeat in range(args.repeat):
        for data in frames:
            for kind, style in _IMAGE_STYLES.items():
                array = data[kind]
                order = list(encoders.items())
                if repeat % 2:
                    order.reverse()  # neither end of the round gets a warmer cache every time
                for name, encode in order:
                    start = time.perf_counter()
                    png = encode(array, style)
                    times[(name, kind)].append(time.perf_counter() - start)
                    if repeat == 0:
                        sizes[(name, kind)] += len(png)
                        with Image.open(io.BytesIO(png)) as image:
                            image.load()
                            mode16 = image.mode in ("I;16", "I;16B", "I;16L")
                            decoded = np.asarray(image, dtype=np.uint16 if mode16 else None)
                        identical[name] &= decoded.dtype == array.dtype and np.array_equal(decoded, array)

    def per_frame(name):
        return sum(statistics.median(times[(name, kind)]) for kind in _IMAGE_STYLES)

    base = per_frame("hspose")
    print(f"{len(frames)} frames 640x480, zlib level {args.level}, {args.repeat} interleaved rounds; median ms")
    header = "".join(f"{kind:>9}" for kind in _IMAGE_STYLES)
    print(f"{'encoder':<30}{header}{'frame':>9}{'vs hspose':>10}{'KiB/frame':>10}  reads back identical")
    for name in encoders:
        cells = "".join(f"{1000 * statistics.median(times[(name, kind)]):>9.2f}" for kind in _IMAGE_STYLES)
        kib = sum(sizes[(name, kind)] for kind in _IMAGE_STYLES) / len(frames) / 1024
        print(f"{name:<30}{cells}{1000 * per_frame(name):>9.2f}{per_frame(name) / base:>10.2f}{kib:>10.0f}"
              f"  {identical[name]}")
    print("styles:", {kind: (style, STRATEGY_NAMES.get(_style_strategy(style), "?"))
                      for kind, style in _IMAGE_STYLES.items()})


def _style_strategy(style: str) -> int:
    from hspose.synth import writer

    return writer.PNG_STYLES[style][1]


if __name__ == "__main__":
    main()
