"""Width ratio along the true skeleton and component recall, on hand-made masks."""

from __future__ import annotations

import numpy as np
import pytest

import crackess
from crackess.metrics.thin import ThinCrackMetrics, component_hits, width_samples


def _band(width, shape=(100, 120), row=50):
    m = np.zeros(shape, bool)
    m[row - width // 2:row - width // 2 + width, 10:110] = True
    return m


@pytest.mark.parametrize("w", [3, 5, 9, 21])
def test_width_ratio_of_a_band_against_a_5px_crack(w):
    gt = _band(5)
    met = ThinCrackMetrics()
    met.update(_band(w), gt)
    out = met.compute()
    assert out["true_width_median"] == 5 and out["pred_width_median"] == w
    assert out["width_ratio"] == pytest.approx(w / 5)
    assert out["component_recall"] == 1.0 and out["components"] == 1


def test_a_missed_crack_lowers_component_recall_but_not_the_width():
    gt = _band(5) | _band(5, row=85)
    pred = _band(5)
    f, n = component_hits(pred, gt)
    assert (f, n) == (1, 2)
    t, p = width_samples(pred, gt)
    assert len(t) > 0 and np.median(p) / np.median(t) == 1
    # a prediction shifted 4 px still finds the crack within 5 px, 8 px does not
    assert component_hits(np.roll(_band(5), 4, 0), _band(5)) == (1, 1)
    assert component_hits(np.roll(_band(5), 8, 0), _band(5)) == (0, 1)


def test_empty_inputs_and_bad_shapes():
    met = ThinCrackMetrics()
    met.update(np.zeros((10, 10), bool), np.zeros((10, 10), bool))
    out = met.compute()
    assert np.isnan(out["width_ratio"]) and np.isnan(out["component_recall"])
    with pytest.raises(crackess.InputError):
        width_samples(np.zeros((5, 5)), np.zeros((6, 5)))
