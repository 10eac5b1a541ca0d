"""Detector training targets from crack masks.

Boxes come from masks with the crack rule of :mod:`crackess.data.boxes`
(8-connected components; fragments whose gap is at most ``merge_gap``
background pixels are one crack; cracks under ``min_area`` pixels dropped).
Boxes are derived at the image's own resolution, before any resizing, so the
rule's pixel distances mean the same thing for every input size. The
geometric augmentation here then moves image and boxes together.

Frames: ``boxes`` in *original* pixels (xyxy, exclusive right/bottom edge as
in :mod:`crackess.data.boxes`) go in; ``xyxy`` in *network-input* pixels and
normalised ``cx, cy, w, h`` (the loss's :class:`~crackess.detect.loss.DetTargets`)
come out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
import torch

from ..data.boxes import DEFAULT_MERGE_GAP, DEFAULT_MIN_AREA, mask_to_boxes
from ..errors import InputError
from .box_ops import xyxy_to_xywh
from .letterbox import PAD_VALUE
from .loss import DetTargets


@dataclass
class PlacedImage:
    """An image placed on the network canvas, with its boxes.

    ``image`` ``(S, S, 3)`` uint8 RGB; ``boxes`` ``(K, 4)`` float32 xyxy in
    canvas pixels; ``matrix`` ``(2, 3)`` maps original → canvas pixels.
    """

    image: np.ndarray
    boxes: np.ndarray
    matrix: np.ndarray


def crack_boxes(mask: np.ndarray, merge_gap: int = DEFAULT_MERGE_GAP, min_area: int = DEFAULT_MIN_AREA) -> np.ndarray:
    """``(K, 4)`` float32 xyxy crack boxes of an ``(H, W)`` mask, in mask pixels."""
    return mask_to_boxes(mask, merge_gap=merge_gap, min_area=min_area)


def place(image: np.ndarray, boxes: np.ndarray, size: int, rng: np.random.Generator | None = None,
          scale_range: tuple[float, float] = (0.6, 1.4), min_visible: float = 0.25, min_side: float = 2.0
          ) -> PlacedImage:
    """Letterbox ``image`` onto a ``size × size`` canvas, optionally at a random scale and offset.

    Without ``rng``: the square letterbox (centred, pad 114). With ``rng``:
    the letterbox scale times a log-uniform factor from ``scale_range`` and a
    uniformly random position, so zoomed-in images are cropped and zoomed-out
    ones float on a grey canvas. Boxes are moved with the same affine map,
    clipped to the canvas, and dropped when less than ``min_visible`` of their
    area or less than ``min_side`` px of a side remains.
    """
    if image.ndim != 3 or image.dtype != np.uint8:
        raise InputError(f"place() needs an (H, W, 3) uint8 image, got {image.shape} {image.dtype}")
    h0, w0 = image.shape[:2]
    r = min(size / h0, size / w0)
    if rng is not None:
        lo, hi = scale_range
        r *= float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    nw, nh = w0 * r, h0 * r
    if rng is None:
        tx, ty = (size - nw) / 2, (size - nh) / 2
    else:
        tx = rng.uniform(min(0.0, size - nw), max(0.0, size - nw))
        ty = rng.uniform(min(0.0, size - nh), max(0.0, size - nh))
    mat = np.array([[r, 0, tx], [0, r, ty]], np.float64)
    interp = cv2.INTER_AREA if r < 1 else cv2.INTER_LINEAR
    canvas = cv2.warpAffine(image, mat, (size, size), flags=interp, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=(PAD_VALUE,) * 3)
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    if len(b):
        moved = b * r + np.array([tx, ty, tx, ty])
        clipped = np.clip(moved, 0, size)
        area = (moved[:, 2] - moved[:, 0]) * (moved[:, 3] - moved[:, 1])
        vis = (clipped[:, 2] - clipped[:, 0]) * (clipped[:, 3] - clipped[:, 1])
        keep = (vis >= min_visible * np.maximum(area, 1e-9)) & \
               ((clipped[:, 2] - clipped[:, 0]) >= min_side) & ((clipped[:, 3] - clipped[:, 1]) >= min_side)
        b = clipped[keep]
    return PlacedImage(np.ascontiguousarray(canvas), b.astype(np.float32), mat)


def targets_from_boxes(boxes: Sequence[np.ndarray | torch.Tensor], input_hw: tuple[int, int],
                       labels: Sequence[np.ndarray | torch.Tensor] | None = None) -> DetTargets:
    """Per-image xyxy input-pixel boxes → flat :class:`DetTargets` (normalised cx, cy, w, h).

    An image with no boxes simply contributes no rows.
    """
    h, w = input_hw
    norm = torch.tensor([w, h, w, h], dtype=torch.float32)
    idx, cls, bxs = [], [], []
    for i, b in enumerate(boxes):
        t = torch.as_tensor(np.asarray(b, np.float32)).reshape(-1, 4)
        if len(t) == 0:
            continue
        idx.append(torch.full((len(t),), float(i)))
        lab = torch.zeros(len(t)) if labels is None else torch.as_tensor(labels[i], dtype=torch.float32).view(-1)
        cls.append(lab.view(-1, 1))
        bxs.append(xyxy_to_xywh(t) / norm)
    if not bxs:
        return DetTargets(torch.zeros(0), torch.zeros(0, 1), torch.zeros(0, 4))
    return DetTargets(torch.cat(idx), torch.cat(cls), torch.cat(bxs))


__all__ = ["PlacedImage", "crack_boxes", "place", "targets_from_boxes"]
