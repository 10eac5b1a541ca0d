"""Letterbox preprocessing and the way back to original-image pixels.

The rules are those of the upstream YOLOv8 predictor (release 8.4): scale by
``r = min(H_t / h0, W_t / w0)`` (upscaling allowed), round the new size with
Python's ``round``, resize with OpenCV ``INTER_LINEAR`` and pad with 114.

* ``mode="rect"``: pad only up to the next multiple of 32 (what
  ``model.predict`` does for one image): 480×800 → 384×640.
* ``mode="square"``: pad to the full target (fixed-shape exports, training).

Frames: the *original* frame is the caller's image (x right, y down, pixel
units, ``0 … w0``); the *input* frame is the letterboxed network input.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .._checks import check_rgb_image
from ..errors import ImageError, InputError

PAD_VALUE = 114


@dataclass(frozen=True)
class Letterbox:
    """Geometry of one letterbox: original ``(h0, w0)`` → input ``(H, W)``.

    ``scale`` is ``r``; ``new_hw`` the resized image size inside the canvas;
    ``pad_*`` the padding in input pixels.
    """

    orig_hw: tuple[int, int]
    input_hw: tuple[int, int]
    new_hw: tuple[int, int]
    scale: float
    pad_top: int
    pad_bottom: int
    pad_left: int
    pad_right: int

    @property
    def gain_xy(self) -> tuple[float, float]:
        """Per-axis gain input/original (the 8.4 scale-back rule uses these, not ``scale``)."""
        return self.new_hw[1] / self.orig_hw[1], self.new_hw[0] / self.orig_hw[0]


def _target_hw(size: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(size, int) and not isinstance(size, bool):
        hw = (size, size)
    elif isinstance(size, (tuple, list)) and len(size) == 2 and all(isinstance(v, int) for v in size):
        hw = (int(size[0]), int(size[1]))
    else:
        raise InputError(f"letterbox size must be an int or (h, w), got {size!r}")
    if hw[0] <= 0 or hw[1] <= 0 or hw[0] % 32 or hw[1] % 32:
        raise InputError(f"letterbox size must be positive multiples of 32, got {hw[0]}×{hw[1]}")
    return hw


def letterbox_params(orig_hw: tuple[int, int], size: int | tuple[int, int] = 640, mode: str = "rect",
                     stride: int = 32) -> Letterbox:
    """The letterbox geometry for an image of size ``orig_hw`` (pure arithmetic)."""
    if mode not in ("rect", "square"):
        raise InputError(f"letterbox mode must be 'rect' or 'square', got {mode!r}")
    h0, w0 = int(orig_hw[0]), int(orig_hw[1])
    if h0 <= 0 or w0 <= 0:
        raise ImageError(f"image has an empty side: {h0}×{w0}")
    th, tw = _target_hw(size)
    r = min(th / h0, tw / w0)
    new_w, new_h = max(int(round(w0 * r)), 1), max(int(round(h0 * r)), 1)
    dw, dh = tw - new_w, th - new_h
    if mode == "rect":
        dw, dh = dw % stride, dh % stride
    half_w, half_h = dw / 2, dh / 2
    top, bottom = int(round(half_h - 0.1)), int(round(half_h + 0.1))
    left, right = int(round(half_w - 0.1)), int(round(half_w + 0.1))
    return Letterbox((h0, w0), (new_h + top + bottom, new_w + left + right), (new_h, new_w), r,
                     top, bottom, left, right)


def check_image(image: np.ndarray) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 RGB array, or :class:`ImageError` naming what is wrong (the rules of
    :func:`crackess._checks.check_rgb_image`, without its float conversion)."""
    return check_rgb_image(image, allow_float=False)


def letterbox(image: np.ndarray, size: int | tuple[int, int] = 640, mode: str = "rect",
              pad_value: int = PAD_VALUE) -> tuple[np.ndarray, Letterbox]:
    """Resize and pad an ``(h0, w0, 3)`` uint8 image; returns ``((H, W, 3) uint8, Letterbox)``.

    Channel order is kept (pass RGB: the network expects RGB).
    """
    check_image(image)
    lb = letterbox_params(image.shape[:2], size, mode)
    out = image
    if (lb.new_hw[0], lb.new_hw[1]) != tuple(image.shape[:2]):
        out = cv2.resize(image, (lb.new_hw[1], lb.new_hw[0]), interpolation=cv2.INTER_LINEAR)
    if lb.pad_top or lb.pad_bottom or lb.pad_left or lb.pad_right:
        out = cv2.copyMakeBorder(out, lb.pad_top, lb.pad_bottom, lb.pad_left, lb.pad_right,
                                 cv2.BORDER_CONSTANT, value=(pad_value,) * 3)
    return np.ascontiguousarray(out), lb


def letterbox_tensor(image: torch.Tensor, lb: Letterbox) -> torch.Tensor:
    """``(1, 3, H, W)`` RGB 0..255 -> the detector input ``(1, 3, Hi, Wi)`` in 0..1.

    The geometry is upstream's (:func:`~crackess.detect.letterbox_params`);
    the resize is bilinear with half-pixel centres, which is what OpenCV's
    ``INTER_LINEAR`` computes up to its 8-bit rounding.
    """
    x = image
    if tuple(lb.new_hw) != tuple(lb.orig_hw):
        x = F.interpolate(x, size=tuple(lb.new_hw), mode="bilinear", align_corners=False)
    if lb.pad_top or lb.pad_bottom or lb.pad_left or lb.pad_right:
        x = F.pad(x, (lb.pad_left, lb.pad_right, lb.pad_top, lb.pad_bottom), value=float(PAD_VALUE))
    return x / 255.0


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """``(H, W, 3)`` uint8 → ``(1, 3, H, W)`` float32 in ``[0, 1]`` (no mean/std)."""
    check_image(image)
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255.0


def boxes_to_original(boxes: torch.Tensor, lb: Letterbox, clip: bool = True) -> torch.Tensor:
    """xyxy boxes ``(..., 4)`` in input pixels → original-image pixels.

    8.4 rule: per-axis gains ``new_w / w0`` and ``new_h / h0``; the padding is
    recomputed from the shapes (it equals the letterbox's left/top padding);
    then clip x to ``[0, w0]`` and y to ``[0, h0]``.
    """
    h_in, w_in = lb.input_hw
    new_h, new_w = lb.new_hw
    h0, w0 = lb.orig_hw
    pad_x = round((w_in - new_w) / 2 - 0.1)
    pad_y = round((h_in - new_h) / 2 - 0.1)
    gx, gy = new_w / w0, new_h / h0
    # Built with stack, not in-place slice writes: those export as ScatterND, and the
    # single-graph pipeline export traces this function.
    x1, y1, x2, y2 = boxes.unbind(-1)
    xs = [(x1 - pad_x) / gx, (x2 - pad_x) / gx]
    ys = [(y1 - pad_y) / gy, (y2 - pad_y) / gy]
    if clip:
        xs = [v.clamp(0, w0) for v in xs]
        ys = [v.clamp(0, h0) for v in ys]
    return torch.stack([xs[0], ys[0], xs[1], ys[1]], dim=-1)


def boxes_to_input(boxes: torch.Tensor, lb: Letterbox) -> torch.Tensor:
    """Inverse of :func:`boxes_to_original` (without clipping): original → input pixels."""
    gx, gy = lb.gain_xy
    out = boxes.clone()
    out[..., 0::2] = out[..., 0::2] * gx + lb.pad_left
    out[..., 1::2] = out[..., 1::2] * gy + lb.pad_top
    return out


__all__ = ["Letterbox", "letterbox", "letterbox_params", "letterbox_tensor", "to_tensor", "boxes_to_original",
           "boxes_to_input", "check_image", "PAD_VALUE"]
