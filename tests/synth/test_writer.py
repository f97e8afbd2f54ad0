"""The numpy/zlib PNG writer, the OBJ text and the morphology used for simulated detections."""

import io

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from hspose.synth.detections import _dilate, _erode
from hspose.synth.writer import PNG_STYLES, encode_mask, obj_text, png_bytes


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
