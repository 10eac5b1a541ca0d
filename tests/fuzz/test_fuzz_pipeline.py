"""Pipeline(image, boxes=...) on generated images and boxes: a CrackResult of the image's size, or a typed error."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from crackess.errors import CrackessError, InputError

from . import cases as C

FAST = settings(max_examples=40, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck))

# Box kinds and aspect ratios once excluded here for bugs now fixed (see the regressions below).
KNOWN_BAD_BOX_KINDS: tuple[str, ...] = ()
MAX_ASPECT = 400


@FAST
@given(C.images(max_aspect=MAX_ASPECT), C.boxes(exclude=KNOWN_BAD_BOX_KINDS), st.integers(0, 1))
def test_pipeline_result_or_typed_error(tiny_pipes, image, bxs, which):
    C.check_pipeline(tiny_pipes[which], image, bxs)


@settings(max_examples=20, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(C.boxes(hw=(24, 30), exclude=KNOWN_BAD_BOX_KINDS))
def test_valid_image_any_boxes(tiny_pipes, bxs):
    img = np.random.default_rng(1).integers(0, 256, (24, 30, 3), dtype=np.uint8)
    assert C.check_pipeline(tiny_pipes[1], img, bxs) in ("ok", "PromptError", "InputError")


@pytest.mark.parametrize("shape", [(1, 1, 3), (1, 120, 3), (120, 1, 3), (2, 60, 3)])
@pytest.mark.parametrize("with_boxes", [False, True])
def test_extreme_shapes_within_aspect_limit(tiny_pipes, shape, with_boxes):
    img = np.full(shape, 128, np.uint8)
    bxs = [[0, 0, shape[1], shape[0]]] if with_boxes else None
    r = tiny_pipes[1](img, boxes=bxs)
    assert r.mask.shape == shape[:2] and r.mask.dtype == bool


def test_a_long_box_list_is_refused_not_cut(tiny_pipes):
    img = np.random.default_rng(2).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 20, (5000, 2))
    with pytest.raises(InputError, match="5000 boxes given.*max_boxes=4"):
        tiny_pipes[0](img, boxes=np.hstack([xy, xy + 8]))
    r = tiny_pipes[0](img, boxes=np.hstack([xy, xy + 8])[:4])
    assert len(r.boxes) == 4 and r.mask.shape == (32, 32)


# --------------------------------------------------------------- bugs the suite found (fixed; kept as regressions)

@pytest.mark.parametrize("bxs", ["0 0 5 5", [[0, 0, 5, 5], [1, 2, 3]], [["a", "b", "c", "d"]], object()])
def test_regression_non_numeric_boxes(tiny_pipes, bxs):
    img = np.zeros((16, 16, 3), np.uint8)
    with pytest.raises(CrackessError):
        tiny_pipes[0](img, boxes=bxs)


def test_regression_extreme_aspect(tiny_pipes):
    r = tiny_pipes[0](np.zeros((1, 300, 3), np.uint8), boxes=[[0, 0, 300, 1]])
    assert r.mask.shape == (1, 300)
