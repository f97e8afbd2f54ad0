"""The PNG writer, the OBJ text and the morphology used for simulated detections."""

import io
import struct
import zlib

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from hspose.synth.detections import _dilate, _erode
from hspose.synth.writer import PNG_STYLES, encode_mask, obj_text, png_bytes, rgb_image


def _images(rng):
    depth = (rng.random((37, 53)) * 4000).astype(np.uint16)
    depth[:5] = 0
    depth[-1] = 65535
    color = rng.integers(0, 256, size=(37, 53, 3), dtype=np.uint8)
    mask = encode_mask(np.where(rng.random((37, 53)) < 0.3, 2, 255).astype(np.uint8))
    return depth, color, mask


@pytest.mark.parametrize("style", sorted(PNG_STYLES))
@pytest.mark.parametrize("level", [0, 1, 6])
def test_png_round_trips_through_pillow(style, level):
    for array in _images(np.random.default_rng(level)):
        data = png_bytes(array, level, style)
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        image = Image.open(io.BytesIO(data))
        image.load()  # checks the zlib stream and the chunk CRCs
        back = np.asarray(image)
        assert back.dtype == array.dtype and np.array_equal(back, array)
        assert png_bytes(array, level, style) == data  # deterministic


def _row_filters(data: bytes, row_bytes: int) -> set:
    """The filter type byte of every row of a PNG (the byte before each row of the inflated IDAT)."""
    idat, at = b"", 8
    while at < len(data):
        length, tag = struct.unpack(">I4s", data[at : at + 8])
        if tag == b"IDAT":
            idat += data[at + 8 : at + 8 + length]
        at += 12 + length
    raw = zlib.decompress(idat)
    return {raw[i] for i in range(0, len(raw), row_bytes + 1)}


@pytest.mark.parametrize("style", sorted(PNG_STYLES))
def test_png_rows_use_the_style_filter_and_level_0_stores_them(style):
    depth, color, _ = _images(np.random.default_rng(3))
    expected = {"none": 0, "sub": 1, "up": 2}[PNG_STYLES[style][0]]
    for array, row_bytes in ((depth, 2 * 53), (color, 3 * 53)):
        assert _row_filters(png_bytes(array, 1, style), row_bytes) == {expected}
        assert _row_filters(png_bytes(array, 0, style), row_bytes) == {0}
        assert len(png_bytes(array, 0, style)) > array.nbytes  # stored, not deflated


def test_rgb_image_views_encode_like_plain_arrays():
    color = np.random.default_rng(4).integers(0, 256, size=(9, 7, 3), dtype=np.uint8)
    view = rgb_image(color.shape[:2])
    view[...] = color
    assert not view.flags.c_contiguous and view[:, :, ::-1].flags.c_contiguous  # BGR memory
    assert png_bytes(view, 1, "photo") == png_bytes(color, 1, "photo")
    back = np.asarray(Image.open(io.BytesIO(png_bytes(view, 1, "photo"))))
    assert np.array_equal(back, color)


def test_png_rejects_what_it_cannot_write():
    with pytest.raises(ValueError, match="uint16"):
        png_bytes(np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="style"):
        png_bytes(np.zeros((4, 4), np.uint16), 1, "jpeg")
    with pytest.raises(ValueError, match="compress_level"):
        png_bytes(np.zeros((4, 4), np.uint16), 10)


def test_obj_text_layout():
    text = obj_text(np.array([[0.1, -2e-9, 2.0], [1, 2, 3]]), np.array([[0, 1, 1]]))
    assert text == "v 0.100000 -0.000000 2.000000\nv 1.000000 2.000000 3.000000\nf 1 2 2\n"


def test_cross_morphology_matches_scipy():
    rng = np.random.default_rng(0)
    for _trial in range(60):
        h, w = rng.integers(1, 30, size=2)
        m = rng.random((h, w)) < rng.uniform(0.2, 0.9)
        for iterations in (1, 2, 3):
            assert np.array_equal(_erode(m, iterations), ndimage.binary_erosion(m, iterations=iterations))
            assert np.array_equal(_dilate(m, iterations), ndimage.binary_dilation(m, iterations=iterations))
