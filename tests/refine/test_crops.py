"""ROI crops and frame changes used by CMRM and the pipeline."""

from __future__ import annotations

import numpy as np
import torch

from .graphs import paste_from_crops
from crackess.refine.crops import (
    boxes_to_crop_frame,
    crop_images,
    crop_valid_mask,
    enlarge_boxes,
    sample_into_crops,
)


def test_enlarge_by_20_percent_and_clip():
    b = torch.tensor([[100.0, 100.0, 200.0, 150.0], [0.0, 0.0, 50.0, 50.0], [10.0, 10.0, 10.0, 10.0]])
    r = enlarge_boxes(b, (300, 400))
    assert torch.allclose(r[0], torch.tensor([90.0, 95.0, 210.0, 155.0]))
    assert torch.allclose(r[1], torch.tensor([0.0, 0.0, 55.0, 55.0]))
    assert (r[2, 2] - r[2, 0]) >= 8 and (r[2, 3] - r[2, 1]) >= 8


def test_crop_matches_a_direct_cut_and_resize():
    rng = np.random.default_rng(0)
    img = (rng.random((120, 160, 3)) * 255).astype(np.float32)
    img = np.ascontiguousarray(np.repeat(np.repeat(img[::4, ::4], 4, 0), 4, 1))  # smooth enough for bilinear
    roi = torch.tensor([[40.0, 20.0, 104.0, 52.0]])  # 64 x 32 -> 128 x 64 at size 128
    crop = crop_images(torch.from_numpy(img).permute(2, 0, 1)[None], roi, 128)[0].permute(1, 2, 0).numpy()
    import cv2

    ref = cv2.resize(img[20:52, 40:104], (128, 64), interpolation=cv2.INTER_LINEAR)
    assert np.abs(crop[:64] - ref).mean() < 2.0
    assert np.all(crop[66:] == 0)  # padding below the ROI
    valid = crop_valid_mask(roi, 128)[0, 0]
    assert valid[:64].all() and not valid[65:].any()


def test_boxes_to_crop_frame():
    roi = torch.tensor([[40.0, 20.0, 104.0, 52.0]])
    box = torch.tensor([[50.0, 25.0, 90.0, 45.0]])
    assert torch.allclose(boxes_to_crop_frame(box, roi, 128), torch.tensor([[20.0, 10.0, 100.0, 50.0]]))


def test_sample_then_paste_round_trip():
    h, w = 96, 128
    yy, xx = np.mgrid[:h, :w]
    full = torch.from_numpy(((xx - 60) ** 2 / 900 + (yy - 50) ** 2 / 400 < 1).astype(np.float32) * 10 - 5)
    rois = torch.tensor([[20.0, 20.0, 100.0, 84.0]])
    crop = sample_into_crops(full[None, None], rois, 64, 64, src_scale=1.0, fill=-20.0)
    back = paste_from_crops(crop, rois, 64, (h, w))[0, 0]
    inside = np.zeros((h, w), bool)
    inside[22:82, 22:98] = True
    agree = ((back > 0) == (full > 0)).numpy()[inside].mean()
    assert agree > 0.97
    assert (back[~torch.from_numpy(inside)][:10] < 0).all()
