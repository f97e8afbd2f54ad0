"""Fixtures of the inference tests (helpers in ``inference_helpers``)."""

import pytest
from inference_helpers import CATEGORIES, render_boxes, small_model

from hspose.geometry.camera import REAL275


@pytest.fixture(scope="session")
def scene():
    depth, masks = render_boxes()
    return {"depth": depth, "masks": masks, "categories": list(CATEGORIES), "K": REAL275.as_matrix()}


@pytest.fixture(scope="session")
def model_d0():
    return small_model("D0")


@pytest.fixture(scope="session")
def model_a0():
    return small_model("A0")
