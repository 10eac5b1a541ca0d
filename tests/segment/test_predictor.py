"""Predictor behaviour beyond the fixture: batching, mixing prompts, shapes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crackess.segment import EdgeSAM, SamPredictor
from crackess.segment.transforms import get_preprocess_shape, model_input_hw


@pytest.fixture(scope="module")
def pred(edgesam, parity):
    p = SamPredictor(edgesam)
    p.set_image(parity["raw.image"].numpy())
    return p


BOXES = np.array([[64, 48, 400, 360], [300, 100, 620, 470], [10, 10, 90, 200]], dtype=np.float64)


def test_predict_batch_equals_one_call_per_box(pred, one_thread):
    masks, iou, low = pred.predict_batch(boxes=BOXES, multimask_output=False, return_logits=True)
    assert masks.shape == (3, 1, 480, 640) and iou.shape == (3, 1) and low.shape == (3, 1, 256, 256)
    for k, box in enumerate(BOXES):
        m1, i1, l1 = pred.predict(box=box, multimask_output=False, return_logits=True)
        assert np.abs(m1 - masks[k]).max() <= 1e-4
        assert np.abs(i1 - iou[k]).max() <= 1e-5


def test_predict_batch_uses_one_decoder_call(pred):
    calls = []
    h = pred.model.mask_decoder.register_forward_hook(lambda m, i, o: calls.append(o[0].shape[0]))
    try:
        pred.predict_batch(boxes=np.tile(BOXES, (5, 1)))
    finally:
        h.remove()
    assert calls == [15]


def test_predict_batch_multimask_shapes(pred):
    masks, iou, low = pred.predict_batch(boxes=BOXES, multimask_output=True)
    assert masks.shape == (3, 3, 480, 640) and masks.dtype == bool
    assert iou.shape == (3, 3) and low.shape == (3, 3, 256, 256)


def test_boxes_mixed_with_points_and_padding(pred, one_thread):
    coords = np.array([[[200, 150], [0, 0]], [[400, 300], [500, 200]], [[50, 100], [0, 0]]], dtype=np.float64)
    labels = np.array([[1, -1], [1, 0], [0, -1]])
    masks, iou, _ = pred.predict_batch(boxes=BOXES, point_coords=coords, point_labels=labels, return_logits=True)
    assert masks.shape == (3, 1, 480, 640)
    # The second set equals a single call with the same box and points.
    m1, i1, _ = pred.predict(point_coords=coords[1], point_labels=labels[1], box=BOXES[1], multimask_output=False,
                             return_logits=True)
    assert np.abs(m1 - masks[1]).max() <= 1e-4
    # Points change the result: the prompt really reaches the decoder.
    m0, _, _ = pred.predict(box=BOXES[1], multimask_output=False, return_logits=True)
    assert np.abs(m0 - masks[1]).max() > 1e-3


def test_padding_points_coordinates_are_ignored(pred):
    coords = np.array([[[400, 300], [500, 200]]], dtype=np.float64)
    coords2 = np.array([[[400, 300], [10, 470]]], dtype=np.float64)
    labels = np.array([[1, -1]])
    a = pred.predict_batch(point_coords=coords, point_labels=labels, return_logits=True)[0]
    b = pred.predict_batch(point_coords=coords2, point_labels=labels, return_logits=True)[0]
    assert np.array_equal(a, b)


def test_mask_input_is_used(pred):
    box = BOXES[0]
    m, _, low = pred.predict(box=box, multimask_output=False, return_logits=True)
    m2, _, _ = pred.predict(box=box, mask_input=low, multimask_output=False, return_logits=True)
    assert m2.shape == m.shape and np.abs(m2 - m).max() > 1e-4


def test_bgr_format_reverses_channels(edgesam, parity):
    img = parity["raw.image"].numpy()
    a = SamPredictor(edgesam)
    a.set_image(img)
    b = SamPredictor(edgesam)
    b.set_image(np.ascontiguousarray(img[..., ::-1]), image_format="BGR")
    assert torch.equal(a.features, b.features)


def test_float_image_on_255_scale_matches_uint8(edgesam, parity):
    img = parity["raw.image"].numpy()[:64, :96]
    a = SamPredictor(edgesam)
    a.set_image(img)
    b = SamPredictor(edgesam)
    b.set_image(img.astype(np.float32))
    assert torch.equal(a.features, b.features)


@pytest.mark.parametrize("hw", [(1, 3000), (3000, 1)])
def test_a_one_pixel_strip_is_embedded_and_prompted(hw):
    # upstream's rounding gives the short side 0 px at 1024 (3000 -> 1024 scales 1 px to 0.34)
    p = SamPredictor(EdgeSAM(img_size=1024))     # random weights: no shared fixtures needed
    p.set_image(np.full((*hw, 3), 128, np.uint8))
    want = (1, 1024) if hw[0] == 1 else (1024, 1)
    assert p.input_size == want == p.preprocess_shape(*hw) and p.original_size == hw
    masks, _, _ = p.predict(box=np.array([0, 0, hw[1], hw[0]], np.float64), multimask_output=False)
    assert masks.shape == (1, *hw)


def test_the_model_size_is_upstreams_wherever_no_side_rounds_to_zero():
    for h in (1, 2, 3, 7, 480, 1024, 2001, 3000):
        for w in (1, 5, 640, 1023, 1024, 3500):
            raw = get_preprocess_shape(h, w, 1024)
            assert model_input_hw(h, w, 1024) == (max(raw[0], 1), max(raw[1], 1))
            if min(raw) > 0:
                assert model_input_hw(h, w, 1024) == raw
