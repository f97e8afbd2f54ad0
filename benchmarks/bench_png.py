"""PNG encoding of synth frames: the numpy + zlib encoder, OpenCV (what synth uses) and Pillow, interleaved.

Usage: .venv/bin/python benchmarks/bench_png.py [--frames 6] [--repeat 5]

Renders ``--frames`` frames of ``hspose synth`` (640x480, 5 objects, half train, half test), then
encodes each image kind (colour uint8 RGB, depth uint16 grey, mask, coord) with every encoder in
turn, round-robin, ``--repeat`` times, so that all encoders see the same machine load. Every
encoder gets the zlib level ``hspose synth`` uses (``--level``, default the SynthOptions default)
and, where the library exposes it, the same row filter and zlib strategy as hspose's style for
that image (``writer.PNG_STYLES``); the libraries' own defaults are measured too. Prints the
median ms per image and per frame (all four images), the ratio to the numpy + zlib encoder that
synth used before, the bytes written, and whether Pillow (what ``hspose.data`` reads with)
decodes every file to the original array.
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import struct
import time
import zlib

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

NATIVE = ("hspose (OpenCV)", "opencv(default)")
STRATEGY_NAMES = {zlib.Z_HUFFMAN_ONLY: "HUFFMAN_ONLY", zlib.Z_DEFAULT_STRATEGY: "DEFAULT", zlib.Z_RLE: "RLE"}


def _frames(count: int) -> list[dict]:
    from hspose.synth.generate import FrameMaker, SynthOptions, _pools
    from hspose.synth.scene import INTRINSICS

    options = SynthOptions(min_objects=5, max_objects=5)
    pools = _pools(0, options.train_instances, options.test_instances, options.distractor_models)
    maker = FrameMaker("unused", 0, INTRINSICS["real"], options, pools)
    splits = ["train", "test"] * count
    return [maker.render_frame(split, index // 2) for index, split in enumerate(splits[:count])]


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(tag)))


def numpy_zlib_png(array: np.ndarray, level: int, style: str) -> bytes:
    """The encoder ``hspose synth`` used before OpenCV: numpy row filters, then zlib (kept as the baseline)."""
    from hspose.synth.writer import PNG_STYLES

    if array.ndim == 2:
        height, width = array.shape
        rows = array.astype(">u2").view(np.uint8).reshape(height, 2 * width)
        bpp, header = 2, struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    else:
        height, width = array.shape[:2]
        rows = np.ascontiguousarray(array).reshape(height, 3 * width)
        bpp, header = 3, struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    kind, strategy = PNG_STYLES[style]
    kind = "none" if level == 0 else kind
    filtered = np.empty((height, rows.shape[1] + 1), np.uint8)
    filtered[:, 0] = {"none": 0, "sub": 1, "up": 2}[kind]
    body = filtered[:, 1:]
    if kind == "sub":
        body[:, :bpp] = rows[:, :bpp]
        np.subtract(rows[:, bpp:], rows[:, :-bpp], out=body[:, bpp:])
    elif kind == "up":
        body[:1] = rows[:1]
        np.subtract(rows[1:], rows[:-1], out=body[1:])
    else:
        body[:] = rows
    deflate = zlib.compressobj(level, zlib.DEFLATED, 15, 9, strategy)
    data = deflate.compress(filtered) + deflate.flush()
    return b"".join([b"\x89PNG\r\n\x1a\n", _chunk(b"IHDR", header), _chunk(b"IDAT", data), _chunk(b"IEND", b"")])


def _encoders(level: int) -> dict:
    from PIL import Image

    from hspose.synth import writer

    def ours(array, style):
        return writer.png_bytes(array, level, style)

    def before(array, style):
        return numpy_zlib_png(array, level, style)

    def pillow_default(array, style):
        buffer = io.BytesIO()
        Image.fromarray(array).save(buffer, "PNG")
        return buffer.getvalue()

    def pillow(array, style):
        # Pillow exposes the zlib level and strategy (``compress_type``), not the row filter.
        buffer = io.BytesIO()
        Image.fromarray(array).save(buffer, "PNG", compress_level=level, compress_type=writer.PNG_STYLES[style][1])
        return buffer.getvalue()

    def opencv_default(array, style):
        import cv2

        ok, data = cv2.imencode(".png", array[:, :, ::-1] if array.ndim == 3 else array)
        assert ok
        return data.tobytes()

    return {"numpy+zlib (before)": before, "hspose (OpenCV)": ours, "pillow(level,strategy)": pillow,
            "pillow(default)": pillow_default, "opencv(default)": opencv_default}


def main() -> None:
    from PIL import Image

    from hspose.synth.frame import IMAGE_STYLES as _IMAGE_STYLES
    from hspose.synth.options import SynthOptions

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
                # The numpy encoder and Pillow get the plain RGB arrays the old synth made; OpenCV
                # gets synth's arrays as they are now (RGB views of BGR memory, writer.rgb_image).
                native = data[kind]
                plain = np.ascontiguousarray(native)
                array = native
                order = list(encoders.items())
                if repeat % 2:
                    order.reverse()  # neither end of the round gets a warmer cache every time
                for name, encode in order:
                    given = native if name in NATIVE else plain
                    start = time.perf_counter()
                    png = encode(given, style)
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

    base = per_frame("numpy+zlib (before)")
    print(f"{len(frames)} frames 640x480, zlib level {args.level}, {args.repeat} interleaved rounds; median ms")
    header = "".join(f"{kind:>9}" for kind in _IMAGE_STYLES)
    print(f"{'encoder':<30}{header}{'frame':>9}{'vs before':>10}{'KiB/frame':>10}  reads back identical")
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
