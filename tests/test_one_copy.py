"""Concepts that exist once: the crack record, the box IoU, the CMRM variant check, the file checks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from crackess import Crack, InputError
from crackess._checks import POINT_VARIANTS, check_point_variant
from crackess.detect.box_ops import box_iou as box_iou_torch
from crackess.metrics import CrackMeasurement
from crackess.metrics.detection import box_iou as box_iou_numpy
from crackess.pipeline.result import measure_mask


def test_a_crack_carries_every_measurement_field():
    meas = {f.name for f in dataclasses.fields(CrackMeasurement)}
    assert meas <= {f.name for f in dataclasses.fields(Crack)}
    m = np.zeros((40, 60), bool)
    m[10:13, 5:55] = True
    (c,) = measure_mask(m, mm_per_px=0.5)
    d = c.to_dict()
    assert set(d) == meas and d["area_mm2"] == pytest.approx(0.25 * c.area_px) and d["elongation"] > 0.9
    assert c.mask.shape == (int(c.bbox_xyxy[3] - c.bbox_xyxy[1]), int(c.bbox_xyxy[2] - c.bbox_xyxy[0]))


def test_tensor_and_numpy_box_iou_agree():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (40, 2))
    wh = rng.uniform(0, 30, (40, 2))
    wh[:5] = 0                                             # degenerate boxes give 0, never NaN
    boxes = np.concatenate([xy, xy + wh], 1)
    a, b = boxes[:25], boxes[10:]
    ref = box_iou_numpy(a, b)
    out = box_iou_torch(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    assert np.isfinite(out).all() and np.abs(out - ref).max() < 1e-12
    batched = box_iou_torch(torch.from_numpy(np.stack([a, a])), torch.from_numpy(np.stack([a, a])))
    assert batched.shape == (2, 25, 25) and torch.allclose(batched[1], torch.from_numpy(box_iou_numpy(a, a)))


@pytest.mark.parametrize("bad", [1, 3, 8, -2, True, 4.5, "4", None])
def test_one_point_variant_check(bad):
    with pytest.raises(InputError, match="0, 2, 4 or 6"):
        check_point_variant(bad)
    assert [check_point_variant(p) for p in POINT_VARIANTS] == [0, 2, 4, 6]
