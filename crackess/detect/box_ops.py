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
    # one (..., N, M) plane per coordinate: a broadcast over a last axis of 2 ran several times
    # slower in onnxruntime (the NMS of a sliced frame pairs 1024 candidates)
    ax1, ay1, ax2, ay2 = (t[..., :, None] for t in a.unbind(-1))
    bx1, by1, bx2, by2 = (t[..., None, :] for t in b.unbind(-1))
    iw = (torch.minimum(ax2, bx2) - torch.maximum(ax1, bx1)).clamp(min=0)
    ih = (torch.minimum(ay2, by2) - torch.maximum(ay1, by1)).clamp(min=0)
    inter = iw * ih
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


def fuse_contained(boxes: torch.Tensor, scores: torch.Tensor, valid: torch.Tensor, threshold: float = 0.5
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One box per crack from the overlapping boxes of neighbouring slices.

    Args:
        boxes: ``(K, 4)`` xyxy, rows in falling score order with the valid rows first (NMS output).
        scores: ``(K,)``; valid: ``(K,)`` bool.
        threshold: a box joins a higher-scoring one when their intersection covers more than
            this share of the smaller box (intersection over the smaller area).

    Returns:
        ``(boxes, scores, valid)`` of the same shapes: each group of joined boxes becomes the
        union box of its members with the score of its best member, kept in that member's row;
        the other members' rows turn invalid and move behind the valid ones (zero boxes and
        scores), so the order stays valid first by falling score.

    A box's *parent* is the first (highest-scoring) valid box it joins; groups are the trees of
    parents, found by pointer doubling, so all steps are fixed-size tensor ops (the exported graph
    runs the same code). Plain NMS keeps both boxes of a crack cut by a slice border, because the
    border box is small and its IoU with the whole-crack box is low; their intersection over the
    smaller box is high.
    """
    # a Python int: the graph's box count is fixed, and TensorRT needs TopK's K as a constant
    k = int(boxes.shape[0])
    if k == 0:
        return boxes, scores, valid
    lt = torch.maximum(boxes[:, None, :2], boxes[None, :, :2])
    rb = torch.minimum(boxes[:, None, 2:], boxes[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)                                       # (K, K)
    area = (boxes[:, 2:] - boxes[:, :2]).clamp(min=0).prod(-1)
    smaller = torch.minimum(area[:, None], area[None, :]).clamp(min=1e-9)
    idx = torch.arange(k, device=boxes.device)
    earlier = idx[:, None] < idx[None, :]                                         # row i before column j
    joins = (inter / smaller > threshold) & earlier & valid[:, None] & valid[None, :]
    # first joining row per column: argmax of a strictly decreasing row weight over the joining rows
    weight = joins.to(boxes.dtype) * (k - idx[:, None]).to(boxes.dtype)
    has_parent = joins.any(0)
    parent = torch.where(has_parent, weight.argmax(0), idx)
    for _ in range(max(1, math.ceil(math.log2(k)))):
        parent = parent[parent]
    member = (parent[None, :] == idx[:, None]) & valid[None, :]                   # (root, member)
    big = torch.finfo(boxes.dtype).max
    lo = torch.where(member[..., None], boxes[None, :, :2], torch.full_like(boxes[None, :, :2], big)).amin(1)
    hi = torch.where(member[..., None], boxes[None, :, 2:], torch.full_like(boxes[None, :, 2:], -big)).amax(1)
    keep = valid & (parent == idx)
    fused = torch.cat([lo, hi], -1) * keep[:, None].to(boxes.dtype)
    # valid rows first, in falling score order (TopK: what the exported graph and TensorRT run)
    order = torch.topk(keep.to(scores.dtype) * 2 + scores * keep.to(scores.dtype), k).indices
    return fused[order], (scores * keep.to(scores.dtype))[order], keep[order]


__all__ = ["xywh_to_xyxy", "xyxy_to_xywh", "box_iou", "ciou", "fuse_contained"]
