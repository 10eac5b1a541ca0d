"""SamPredictor.predict / predict_batch with generated point prompts (wrong labels, NaN, outside, mismatched)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from crackess.errors import PromptError

from . import cases as C


@settings(max_examples=40, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(C.point_prompts())
def test_points_result_or_typed_error(tiny_predictor, p):
    coords, labels, batch = p
    C.check_predictor(tiny_predictor, coords, labels, batch)


@pytest.mark.parametrize("label", [2, -2, 0.5, np.nan, 10**12])
def test_wrong_label_is_named(tiny_predictor, label):
    with pytest.raises(PromptError, match="point_labels"):
        tiny_predictor.predict(np.array([[5.0, 5.0]]), np.array([label]))
