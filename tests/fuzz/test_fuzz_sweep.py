"""Properties for the robustness sweep: checkpoint metadata (class 4), resource caps (class 5)
and honest outputs (class 7) either give a valid value or a typed crackess error, never anything
else, on any input hypothesis can build."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import crackess.checkpoints as ck
from crackess import CheckpointError, ImageError, OutputError
from crackess._files import to_json
from crackess.data.io import as_rgb_uint8
from crackess.detect.checkpoint import MAX_CLASSES, check_imgsz, check_names, check_stride

scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**15, 10**15), st.floats(), st.text(max_size=30))
nested = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.one_of(st.integers(-5, 20), st.text(max_size=4)),
                                                                       inner, max_size=4)),
                      max_leaves=20)
FAST = settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))


@FAST
@given(nested)
def test_names_are_a_clean_mapping_or_a_checkpoint_error(raw):
    try:
        names = check_names(raw, "f.pt")
    except CheckpointError as e:
        assert "'names'" in str(e)
        return
    assert all(isinstance(k, int) and 0 <= k < MAX_CLASSES and isinstance(v, str) for k, v in names.items())


@FAST
@given(st.one_of(st.lists(st.one_of(st.floats(), st.integers(-100, 100), st.booleans()), max_size=5), nested))
def test_strides_are_finite_positive_triples_or_refused(raw):
    try:
        out = check_stride(raw, "f.pt")
    except CheckpointError as e:
        assert "'stride'" in str(e)
        return
    assert len(out) == 3 and all(math.isfinite(v) and v > 0 for v in out)


@FAST
@given(st.one_of(nested, st.lists(st.integers(-10**6, 10**6), min_size=1, max_size=3)))
def test_imgsz_is_in_range_or_refused(raw):
    try:
        v = check_imgsz(raw, "f.pt")
    except CheckpointError as e:
        assert "'imgsz'" in str(e)
        return
    assert v is None or 32 <= v <= 8192


@FAST
@given(st.integers(1, 80), st.integers(1, 80), st.sampled_from([np.uint8, np.uint16, np.float32]),
       st.sampled_from([(), (1,), (3,), (4,)]))
def test_arrays_over_the_cap_are_refused_before_conversion(h, w, dtype, channels):
    cap = 1600
    a = np.broadcast_to(np.zeros((1, 1) + channels, dtype), (h, w) + channels)   # no memory behind it
    if h * w > cap:
        with pytest.raises(ImageError, match="above the cap"):
            as_rgb_uint8(a, max_pixels=cap)
    else:
        try:
            out = as_rgb_uint8(a, max_pixels=cap)
        except ImageError:
            return                                   # refused for another reason (e.g. all-zero float rules)
        assert out.shape == (h, w, 3) and out.dtype == np.uint8


@FAST
@given(st.integers(1, 5000))
def test_tensors_over_the_cap_are_refused_before_any_copy(n):
    cap = 1000
    old = ck.MAX_TENSOR_ELEMENTS
    ck.MAX_TENSOR_ELEMENTS = cap
    try:
        view = torch.zeros(1, dtype=torch.float16).expand(n)
        if n > cap:
            with pytest.raises(CheckpointError, match="above the cap"):
                ck.normalise_state_dict({"w": view})
        else:
            assert ck.normalise_state_dict({"w": view})["w"].dtype == torch.float32
    finally:
        ck.MAX_TENSOR_ELEMENTS = old


@FAST
@given(st.recursive(st.one_of(st.floats(), st.integers(), st.text(max_size=5), st.none()),
                    lambda inner: st.one_of(st.lists(inner, max_size=4),
                                            st.dictionaries(st.text(max_size=4), inner, max_size=4)), max_leaves=15))
def test_json_is_always_strict(obj):
    text = to_json(obj, nonfinite="null")
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    try:
        strict = to_json(obj)
    except OutputError:
        return
    json.loads(strict, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
