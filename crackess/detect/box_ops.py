"""Small pure box functions. Boxes are ``(..., 4)``; the frame is the caller's."""

from __future__ import annotations

import math

import torch


def xywh_to_xyxy(b: torch.Tensor) -> torch.Tensor:
    """Centre form ``cx, cy, w, h`` → corners ``x1, y1, x2, y2``."""
    c, half = b[..., :2], b[..., 2:] / 2
    return torch.cat((c - half, c + half), -1)


def xyxy_to_xywh(b: torch.Tensor) -> torch.Tensor:
    """Corners → centre form."""
    return torch.cat(((b[..., :2] + b[..., 2:]) / 2, b[..., 2:] - b[..., :2]), -1)


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise IoU ``(..., N, M)`` of xyxy boxes ``a (..., N, 4)`` and ``b (..., M, 4)`` (leading
    batch dimensions broadcast); pairs with no area give 0. The package's one tensor box IoU (NMS
    uses it); :func:`crackess.metrics.detection.box_iou` is its NumPy twin for the metrics, and a
    test holds the two equal."""
    lt = torch.maximum(a[..., :, None, :2], b[..., None, :, :2])
    rb = torch.minimum(a[..., :, None, 2:], b[..., None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    area_a = (a[..., 2:] - a[..., :2]).clamp(min=0).prod(-1)
    area_b = (b[..., 2:] - b[..., :2]).clamp(min=0).prod(-1)
    union = area_a[..., :, None] + area_b[..., None, :] - inter
    # inter <= union, so a pair with no area is 0 / eps = 0; no select, whose zero-filled
    # branch an exporter folds into an N x M constant
    return inter / union.clamp(min=1e-12)


def ciou(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Complete IoU of matching xyxy boxes ``a, b (..., 4)`` → ``(..., 1)``.

    ``IoU − ρ²/c² − α·v`` with ``v = 4/π² (atan(w_b/h_b) − atan(w_a/h_a))²``;
    ``α`` is treated as a constant (no gradient through it). ``eps`` is added to
    the heights, to the union and to ``c²`` (the YOLOv8 convention).
    """
    ax1, ay1, ax2, ay2 = a.chunk(4, -1)
    bx1, by1, bx2, by2 = b.chunk(4, -1)
    wa, ha = ax2 - ax1, ay2 - ay1 + eps
    wb, hb = bx2 - bx1, by2 - by1 + eps
    inter = (torch.minimum(ax2, bx2) - torch.maximum(ax1, bx1)).clamp(min=0) * \
            (torch.minimum(ay2, by2) - torch.maximum(ay1, by1)).clamp(min=0)
    union = wa * ha + wb * hb - inter + eps
    iou = inter / union
    cw = torch.maximum(ax2, bx2) - torch.minimum(ax1, bx1)
    ch = torch.maximum(ay2, by2) - torch.minimum(ay1, by1)
    c2 = cw.pow(2) + ch.pow(2) + eps
    rho2 = ((bx1 + bx2 - ax1 - ax2).pow(2) + (by1 + by2 - ay1 - ay2).pow(2)) / 4
    v = (4 / math.pi ** 2) * (torch.atan(wb / hb) - torch.atan(wa / ha)).pow(2)
    with torch.no_grad():
        alpha = v / (v - iou + (1 + eps))
    return iou - (rho2 / c2 + v * alpha)


__all__ = ["xywh_to_xyxy", "xyxy_to_xywh", "box_iou", "ciou"]
