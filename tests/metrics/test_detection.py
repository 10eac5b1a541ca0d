"""crackess.metrics.detection: IoU, matching and 101-point AP50 by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crackess.data.boxes import jitter_boxes, mask_to_boxes
from crackess.data.io import read_mask
from crackess.errors import InputError
from crackess.metrics.detection import DetMetrics, average_precision_101, box_iou


def test_box_iou_by_hand():
    a = np.array([[0, 0, 2, 2]])
    b = np.array([[1, 1, 3, 3], [0, 0, 2, 2], [5, 5, 6, 6], [1, 1, 1, 1]])
    assert box_iou(a, b)[0].tolist() == pytest.approx([1 / 7, 1.0, 0.0, 0.0])


def test_ap_by_hand():
    # 2 GT; predictions by score: TP, FP, TP -> recall .5 .5 1, precision 1 .5 .667
    # envelope 1, .667, .667; recall points 0..0.50 (51) read 1, 0.51..1 (50) read 2/3
    ap = average_precision_101(np.array([True, False, True]), 2)
    assert ap == pytest.approx((51 * 1 + 50 * (2 / 3)) / 101)
    assert average_precision_101(np.array([], bool), 3) == 0.0
    assert math.isnan(average_precision_101(np.array([True]), 0))


def test_matching_through_metrics():
    gt = np.array([[0, 0, 10, 10], [20, 20, 30, 30]], np.float32)
    pred = np.array([[0, 0, 10, 10], [1, 0, 10, 10], [50, 50, 60, 60], [20, 20, 30, 30]], np.float32)
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    m = DetMetrics()
    m.update(pred, scores, gt)
    r = m.compute()
    # duplicate of GT 0 (score .8) and the stray box are false positives: TP FP FP TP
    assert (r.n_gt, r.n_pred, r.tp) == (2, 4, 2)
    assert r.recall == 1.0 and r.precision == 0.5
    # precision 1, .5, .333, .5 -> envelope 1, .5, .5, .5
    assert r.ap50 == pytest.approx((51 * 1 + 50 * 0.5) / 101)


def test_iou_threshold_is_inclusive_and_classes_separate():
    gt = np.array([[0, 0, 10, 10]])
    half = np.array([[0, 0, 10, 5]])  # IoU exactly 0.5
    m = DetMetrics(0.5)
    m.update(half, [1.0], gt)
    assert m.compute().tp == 1
    m = DetMetrics(0.5)
    m.update(gt, [1.0], gt, pred_labels=[1], gt_labels=[0])
    r = m.compute()
    assert r.tp == 0 and r.ap50 == 0.0 and set(r.ap_per_class) == {0}


def test_images_without_predictions_or_gt():
    m = DetMetrics()
    m.update(np.zeros((0, 4)), np.zeros(0), np.array([[0, 0, 5, 5]]))
    m.update(np.array([[0, 0, 5, 5]]), [0.5], np.array([[0, 0, 5, 5]]))
    m.update(np.array([[0, 0, 5, 5]]), [0.4], np.zeros((0, 4)))
    r = m.compute()
    assert r.n_images == 3 and r.recall == 0.5 and r.tp == 1
    none = DetMetrics()
    none.update(np.zeros((0, 4)), [], np.zeros((0, 4)))
    r = none.compute()
    assert math.isnan(r.ap50) and math.isnan(r.recall) and math.isnan(r.precision)


def test_real_masks_gt_as_predictions(data_dir):
    files = sorted((data_dir / "crackforest_cfd" / "masks").glob("*.png"))[:10]
    exact, jittered = DetMetrics(), DetMetrics()
    rng = np.random.default_rng(0)
    for f in files:
        gt = mask_to_boxes(read_mask(f))
        exact.update(gt, np.ones(len(gt)), gt)
        jittered.update(jitter_boxes(gt, rng, scale=0.02, max_shift=2), rng.random(len(gt)), gt)
    assert exact.compute().ap50 == pytest.approx(1.0) and exact.compute().recall == 1.0
    assert jittered.compute().ap50 > 0.9


def test_bad_input():
    m = DetMetrics()
    with pytest.raises(InputError, match="before any update"):
        m.compute()
    with pytest.raises(InputError, match=r"\(K, 4\)"):
        m.update(np.zeros((2, 5)), np.zeros(2), np.zeros((0, 4)))
    with pytest.raises(InputError, match=r"shape \(2,\)"):
        m.update(np.zeros((2, 4)), np.zeros(3), np.zeros((0, 4)))
    with pytest.raises(InputError, match="NaN"):
        m.update(np.zeros((1, 4)), [np.nan], np.zeros((0, 4)))
    with pytest.raises(InputError, match="x1 >= x0"):
        m.update(np.array([[5, 0, 0, 5]]), [1.0], np.zeros((0, 4)))
    with pytest.raises(InputError, match="integer class ids"):
        m.update(np.zeros((1, 4)), [1.0], np.zeros((0, 4)), pred_labels=[0.5])
    with pytest.raises(InputError, match="iou_threshold"):
        DetMetrics(0.0)
