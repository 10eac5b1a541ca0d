"""crackess.metrics.segmentation: definitions, per-image vs pooled, empty masks."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from crackess.data.io import read_mask
from crackess.errors import InputError
from crackess.metrics.segmentation import SegMetrics, confusion_counts, scores_from_counts


def _pair(tp: int, fp: int, fn: int, size: int = 8):
    """Masks with exactly these counts (row-major filling)."""
    pred = np.zeros(size * size, bool)
    gt = np.zeros(size * size, bool)
    pred[:tp] = gt[:tp] = True
    pred[tp:tp + fp] = True
    gt[tp + fp:tp + fp + fn] = True
    return pred.reshape(size, size), gt.reshape(size, size)


def test_hand_values_one_image():
    p, g = _pair(6, 2, 4)
    assert confusion_counts(p, g).tolist() == [[6, 2, 4]]
    # P = 6/8, R = 6/10, IoU = 6/12, Dice = 12/18
    assert scores_from_counts(6, 2, 4).tolist() == pytest.approx([0.75, 0.6, 0.5, 2 / 3])


def test_per_image_mean_differs_from_pooled():
    m = SegMetrics()
    m.update(*_pair(1, 0, 0))      # a tiny crack found exactly: all 1
    m.update(*_pair(10, 10, 10))   # P = R = Dice = 0.5, IoU = 1/3
    r = m.compute()
    assert r.n_images == 2 and (r.tp, r.fp, r.fn) == (11, 10, 10)
    assert r.per_image.precision == pytest.approx(0.75)
    assert r.per_image.recall == pytest.approx(0.75)
    assert r.per_image.iou == pytest.approx((1 + 1 / 3) / 2)
    assert r.per_image.dice == pytest.approx(0.75)
    assert r.pooled.precision == pytest.approx(11 / 21)
    assert r.pooled.recall == pytest.approx(11 / 21)
    assert r.pooled.iou == pytest.approx(11 / 31)
    assert r.pooled.dice == pytest.approx(22 / 42)
    json.dumps(r.to_dict())


def test_empty_mask_rules():
    z = np.zeros((4, 4), bool)
    one = z.copy()
    one[1, 1] = True
    m = SegMetrics()
    s = m.update(np.stack([z, one, z]), np.stack([z, z, one]))
    assert s.tolist() == [[1, 1, 1, 1], [0, 0, 0, 0], [0, 0, 0, 0]]
    r = m.compute()
    assert (r.n_empty_gt, r.n_empty_pred) == (2, 2)
    assert r.per_image.dice == pytest.approx(1 / 3)
    only_empty = SegMetrics()
    only_empty.update(z, z)
    assert only_empty.compute().pooled.dice == 1.0


def test_threshold_is_strict_and_inputs_flexible():
    prob = np.array([[0.5, 0.51, 0.2, 0.9]], np.float32)
    gt = np.array([[1, 1, 0, 0]], np.uint8)
    assert confusion_counts(prob, gt).tolist() == [[1, 1, 1]]  # 0.5 is not crack, like logits > 0
    assert confusion_counts(prob, gt, threshold=0.3).tolist() == [[2, 1, 0]]
    t = torch.from_numpy(prob).view(1, 1, 1, 4)
    assert confusion_counts(t, torch.from_numpy(gt).view(1, 1, 1, 4).bool()).tolist() == [[1, 1, 1]]


def test_merge_equals_one_accumulator():
    rng = np.random.default_rng(0)
    preds = rng.random((6, 10, 10))
    gts = rng.random((6, 10, 10)) > 0.7
    whole = SegMetrics()
    whole.update(preds, gts)
    a, b = SegMetrics(), SegMetrics()
    a.update(preds[:2], gts[:2])
    b.update(preds[2:], gts[2:])
    a.merge(b.counts)
    assert a.compute() == whole.compute()
    assert len(a) == 6 and a.per_image().shape == (6, 4)


def test_real_mask_against_its_dilation(data_dir):
    f = sorted((data_dir / "uav_crack_kaggle" / "masks").glob("*.png"))[0]
    gt = read_mask(f)
    pred = cv2.dilate(gt.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    m = SegMetrics()
    m.update(pred, gt)
    r = m.compute()
    assert r.pooled.recall == 1.0
    assert r.pooled.precision == pytest.approx(gt.sum() / pred.sum())
    assert r.pooled.iou == pytest.approx(gt.sum() / pred.sum())
    assert r.per_image == r.pooled  # one image: both summaries agree
    same = SegMetrics()
    same.update(gt, gt)
    assert same.compute().pooled.dice == 1.0


def test_bad_input():
    m = SegMetrics()
    with pytest.raises(InputError, match="before any update"):
        m.compute()
    with pytest.raises(InputError, match="differ"):
        m.update(np.zeros((4, 4)), np.zeros((4, 5), bool))
    with pytest.raises(InputError, match="NaN"):
        m.update(np.full((2, 2), np.nan), np.zeros((2, 2), bool))
    with pytest.raises(InputError, match=r"\(B, 1, H, W\)"):
        m.update(np.zeros((1, 2, 4, 4)), np.zeros((1, 2, 4, 4)))
    with pytest.raises(InputError, match="numpy array or torch tensor"):
        m.update([[0, 1]], [[0, 1]])
    with pytest.raises(InputError, match="threshold"):
        SegMetrics(threshold=1.5)
    with pytest.raises(InputError, match="dtype"):
        m.update(np.array([["a"]]), np.zeros((1, 1), bool))
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        m.merge(np.zeros((2, 2)))
