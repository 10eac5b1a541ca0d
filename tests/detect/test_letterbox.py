"""Letterbox geometry and pixels against upstream, and the way back to original pixels."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crackess import ImageError, InputError
from crackess.detect import boxes_to_input, boxes_to_original, letterbox, letterbox_params, to_tensor

CASES = [("img480x800", "rect"), ("img480x800", "square"), ("img301x500", "rect"), ("img301x500", "square")]


@pytest.mark.parametrize("img,mode", CASES)
def test_geometry_matches_upstream(parity, img, mode):
    ref = parity[f"{img}_{mode}_letterbox"]
    h0, w0 = parity[f"{img}_rgb"].shape[:2]
    lb = letterbox_params((h0, w0), 640, mode)
    assert lb.scale == pytest.approx(ref["scale"])
    assert list(lb.input_hw) == ref["input_hw"]
    assert [lb.new_hw[1], lb.new_hw[0]] == ref["new_unpad_wh"]
    assert (lb.pad_left, lb.pad_top, lb.pad_right, lb.pad_bottom) == (
        ref["pad_left"], ref["pad_top"], ref["pad_right"], ref["pad_bottom"])


@pytest.mark.parametrize("img,mode", CASES)
def test_pixels_match_upstream_within_one_level(parity, img, mode):
    out, _ = letterbox(parity[f"{img}_rgb"].numpy(), 640, mode)
    ref = parity[f"{img}_{mode}_letterboxed_rgb"].numpy()
    assert out.shape == ref.shape and out.dtype == np.uint8
    diff = np.abs(out.astype(int) - ref.astype(int))
    print(f"{img} {mode}: max level diff {diff.max()}, fraction differing {(diff > 0).mean():.4f}")
    assert diff.max() <= 1


def test_to_tensor_is_the_fixture_network_input(parity):
    img = parity["img480x800_rect_letterboxed_rgb"].numpy()
    x = to_tensor(img)
    assert torch.equal(x, parity["img480x800_rect_letterboxed_rgb"].permute(2, 0, 1)[None].float() / 255)


@pytest.mark.parametrize("img,mode", CASES)
def test_scale_back_matches_upstream(parity, img, mode):
    h0, w0 = parity[f"{img}_rgb"].shape[:2]
    lb = letterbox_params((h0, w0), 640, mode)
    got = boxes_to_original(parity[f"{img}_{mode}_dets_input_px"][:, :4], lb)
    ref = parity[f"{img}_{mode}_dets"][:, :4]
    err = (got - ref).abs().max().item()
    print(f"{img} {mode}: scale-back max err {err:.3e} px")
    assert err <= 1e-4
    assert got[:, 0::2].min() >= 0 and got[:, 0::2].max() <= w0
    assert got[:, 1::2].min() >= 0 and got[:, 1::2].max() <= h0


def test_round_trip_and_odd_padding():
    lb = letterbox_params((301, 500), 640, "rect")
    assert (lb.pad_top, lb.pad_bottom, lb.input_hw) == (15, 16, (416, 640))
    b = torch.tensor([[10.0, 20.0, 300.0, 200.0]])
    assert torch.allclose(boxes_to_original(boxes_to_input(b, lb), lb), b, atol=1e-4)


def test_rect_and_square_sizes():
    assert letterbox_params((480, 800), 640, "rect").input_hw == (384, 640)
    assert letterbox_params((480, 800), 640, "square").input_hw == (640, 640)
    assert letterbox_params((1000, 10), 320, "rect").input_hw == (320, 32)
    assert letterbox_params((64, 64), 640, "rect").input_hw == (640, 640)  # upscaling allowed


def test_bad_images_and_sizes():
    with pytest.raises(ImageError, match="uint8"):
        letterbox(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(ImageError, match="shape"):
        letterbox(np.zeros((10, 10), np.uint8))
    with pytest.raises(ImageError, match="empty"):
        letterbox(np.zeros((0, 10, 3), np.uint8))
    with pytest.raises(ImageError, match="numpy"):
        letterbox([[1, 2, 3]])
    with pytest.raises(InputError, match="multiples of 32"):
        letterbox(np.zeros((10, 10, 3), np.uint8), 100)
    with pytest.raises(InputError, match="mode"):
        letterbox(np.zeros((10, 10, 3), np.uint8), 640, "letter")
