"""Boxes from crack masks: detector targets and the paper's GT box prompts.

Coordinate frame
----------------
Boxes are ``(K, 4)`` float32 ``x0, y0, x1, y1`` in the pixel frame of the
mask, with pixel ``(row r, col c)`` covering ``[c, c+1] x [r, r+1]``. A
component whose columns run from ``c0`` to ``c1`` inclusive therefore gets
``x0 = c0, x1 = c1 + 1`` (the same as ``cv2.boundingRect``'s ``x + w``), so a
one-pixel crack has a box of width 1, not 0.

The crack rule (:func:`label_cracks`)
-------------------------------------
A crack mask seldom holds one connected component per crack: thin cracks
break into fragments where they fade, and annotators leave gaps. We group
fragments into *cracks* by pixel distance, not by box distance, because the
boxes of two parallel diagonal cracks overlap widely even when the cracks are
far apart:

1. Label 8-connected components (OpenCV).
2. Two components belong to the same crack when the gap between them, the
   number of background pixels between their nearest pixels in the
   chessboard metric (``max(|dx|, |dy|) - 1``), is at most ``merge_gap``.
   Grouping is transitive (a chain of close fragments is one crack), so the
   result is already the fixed point of repeated pairwise merging. It is
   computed in one pass: dilate with a ``(merge_gap+1)`` square, label the
   8-connected components of the dilated mask, and give each original pixel
   the label under it.
3. Cracks whose total pixel count is below ``min_area`` are dropped (specks
   of annotation noise). The area test comes after grouping, so a dotted
   crack made of many small fragments survives.

``merge_gap=0`` turns merging off (each component is a crack).

The defaults (``merge_gap=10``, ``min_area=16``) come from the masks in
``../shared/data``: at a 10 px gap, fragments of one crack in CRACK500 and
CFD join while separate cracks in the same image stay apart; below 16 px the
components are single-pixel annotation specks.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from ..errors import InputError
from .io import as_bool_mask

DEFAULT_MERGE_GAP = 10
DEFAULT_MIN_AREA = 16


def _check_params(min_area: Any, merge_gap: Any) -> tuple[int, int]:
    for name, v in (("min_area", min_area), ("merge_gap", merge_gap)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise InputError(f"{name} must be a non-negative integer, got {v!r}")
    return int(min_area), int(merge_gap)


def label_cracks(
    mask: Any, *, merge_gap: int = DEFAULT_MERGE_GAP, min_area: int = DEFAULT_MIN_AREA
) -> tuple[np.ndarray, int]:
    """Label each crack of a binary mask (rule in the module docstring).

    Args:
        mask: ``(H, W)`` bool-like mask (see :func:`crackess.data.io.as_bool_mask`).
        merge_gap: largest gap, in background pixels, bridged between fragments.
        min_area: smallest crack kept, in mask pixels (summed over fragments).

    Returns:
        ``(labels, n)``: ``labels`` is ``(H, W)`` int32 with 0 = background
        and ``1..n`` the cracks, numbered in raster order of their first pixel.
        Only mask pixels carry a label; the bridged gaps stay 0.
    """
    m = as_bool_mask(mask)
    min_area, merge_gap = _check_params(min_area, merge_gap)
    m8 = np.ascontiguousarray(m).view(np.uint8)
    if merge_gap > 0:
        k = merge_gap + 1
        # Anchor at the corner: the dilated set contains the original pixels
        # and two pixels join exactly when max(|dx|,|dy|) <= k, i.e. gap <= merge_gap.
        grown = cv2.dilate(m8, np.ones((k, k), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_CONSTANT,
                           borderValue=0)
        _, lab = cv2.connectedComponents(grown, connectivity=8, ltype=cv2.CV_32S)
    else:
        _, lab = cv2.connectedComponents(m8, connectivity=8, ltype=cv2.CV_32S)
    # only the mask's own pixels take a label (the bridged gaps stay 0)
    return _renumber(lab, np.flatnonzero(m), min_area)


def _renumber(lab: np.ndarray, fg: np.ndarray, min_area: int) -> tuple[np.ndarray, int]:
    """Labels ``1..n`` in raster order of each label's first pixel, those under ``min_area``
    pixels dropped; ``fg``: the flat indices (ascending) of the pixels to label. Works on
    ``fg`` alone: a frame-sized gather cost more than the labelling itself."""
    out = np.zeros(lab.size, np.int32)
    if fg.size == 0:
        return out.reshape(lab.shape), 0
    under = lab.reshape(-1)[fg]
    ids, first, counts = np.unique(under, return_index=True, return_counts=True)
    keep = counts >= max(min_area, 1)
    ids, first = ids[keep], first[keep]
    order = np.argsort(first, kind="stable")  # fg ascends, so this is raster order of first pixel
    lut = np.zeros(int(under.max()) + 1, np.int32)
    lut[ids[order]] = np.arange(1, len(ids) + 1, dtype=np.int32)
    out[fg] = lut[under]
    return out.reshape(lab.shape), len(ids)


def boxes_from_labels(labels: np.ndarray, n: int) -> np.ndarray:
    """``(n, 4)`` float32 xyxy boxes of labels ``1..n`` (frame: module docstring)."""
    boxes = np.zeros((n, 4), np.float32)
    if n == 0:
        return boxes
    ys, xs = np.nonzero(labels != 0)     # (a bool scan: numpy's nonzero of an int image is 6x slower)
    x0, y0, x1, y1 = label_bounds(ys, xs, labels[ys, xs] - 1, n)
    boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3] = x0, y0, x1 + 1, y1 + 1
    return boxes


def label_bounds(ys: np.ndarray, xs: np.ndarray, ls: np.ndarray, n: int) -> np.ndarray:
    """``(4, n)`` int64 inclusive pixel bounds ``x0, y0, x1, y1`` of labels ``0..n-1``, from the
    labelled pixels' rows ``ys``, columns ``xs`` and 0-based labels ``ls``; a label without
    pixels keeps ``x0, y0`` at the int64 maximum and ``x1, y1`` at -1."""
    bounds = np.empty((4, n), np.int64)
    bounds[:2] = np.iinfo(np.int64).max
    bounds[2:] = -1
    for row, op, v in ((0, np.minimum, xs), (1, np.minimum, ys), (2, np.maximum, xs), (3, np.maximum, ys)):
        op.at(bounds[row], ls, v)
    return bounds


def mask_to_boxes(
    mask: Any, *, min_area: int = DEFAULT_MIN_AREA, merge_gap: int = DEFAULT_MERGE_GAP
) -> np.ndarray:
    """One box per crack of a binary mask.

    Args:
        mask: ``(H, W)`` bool-like mask.
        min_area, merge_gap: the crack rule of the module docstring.

    Returns:
        ``(K, 4)`` float32 xyxy in mask pixels (``x1``/``y1`` exclusive), in
        raster order of each crack's first pixel; ``(0, 4)`` for an empty mask.
    """
    labels, n = label_cracks(mask, merge_gap=merge_gap, min_area=min_area)
    return boxes_from_labels(labels, n)


GT_PROMPT_MODES = ("merged", "components", "single")


def gt_box_prompts(
    mask: Any,
    *,
    mode: str = "merged",
    min_area: int = DEFAULT_MIN_AREA,
    merge_gap: int = DEFAULT_MERGE_GAP,
) -> np.ndarray:
    """Box prompts from a ground-truth mask: the paper's evaluation protocol.

    The paper replaces the detector's boxes with "the bounding rectangles of
    the ground truth masks" (Section IV-A). We take that to mean the boxes a
    perfect detector would give, so the default is one box per *crack* with
    the same rule the detector is trained on (:func:`mask_to_boxes`): the
    protocol then isolates segmentation quality from detector error, and the
    prompts never include the few-pixel boxes of annotation specks, which are
    degenerate prompts for SAM.

    Args:
        mask: ``(H, W)`` bool-like ground truth.
        mode: ``"merged"`` (default, one box per crack), ``"components"`` (the
            literal reading: one box per 8-connected component, still dropping
            components below ``min_area``), or ``"single"`` (one box around
            every crack pixel).
        min_area, merge_gap: the crack rule; ``merge_gap`` is ignored unless
            ``mode="merged"``.

    Returns:
        ``(K, 4)`` float32 xyxy in mask pixels; ``(0, 4)`` when the mask is
        empty (the caller decides what an image without prompts yields).
    """
    if mode not in GT_PROMPT_MODES:
        raise InputError(f"mode must be one of {GT_PROMPT_MODES}, got {mode!r}")
    if mode == "single":
        m = as_bool_mask(mask)
        _check_params(min_area, merge_gap)
        if int(m.sum()) < max(min_area, 1):
            return np.zeros((0, 4), np.float32)
        return boxes_from_labels(m.astype(np.int32), 1)
    gap = merge_gap if mode == "merged" else 0
    return mask_to_boxes(mask, min_area=min_area, merge_gap=gap)


def as_boxes(boxes: Any, name: str = "boxes", dtype=np.float32) -> np.ndarray:
    """Validate ``(K, 4)`` xyxy boxes (numpy or torch) and return them as ``dtype``; ``(0, 4)`` when empty."""
    try:
        import torch  # torch only for tensor inputs: crackess.data works without it

        if isinstance(boxes, torch.Tensor):
            boxes = boxes.detach().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    b = np.asarray(boxes)
    if b.dtype.kind not in "iuf":
        raise InputError(f"{name} must be numeric, got dtype {b.dtype}")
    if b.size == 0:
        return np.zeros((0, 4), dtype)
    if b.ndim != 2 or b.shape[1] != 4:
        raise InputError(f"{name} must be (K, 4) xyxy, got shape {tuple(b.shape)}")
    b = b.astype(dtype)
    if not np.isfinite(b).all():
        raise InputError(f"{name} contain NaN or Inf")
    if (b[:, 2] < b[:, 0]).any() or (b[:, 3] < b[:, 1]).any():
        raise InputError(f"{name} must be xyxy with x1 >= x0 and y1 >= y0")
    return b


def negative_boxes(mask: np.ndarray, rng: np.random.Generator, count: int, tries: int = 20, margin: int = 3
                   ) -> list[np.ndarray]:
    """Up to ``count`` random boxes (XYXY, image px) that hold no crack pixel within ``margin`` px,
    each from at most ``tries`` draws (a draw budget that finds none adds no box). Sides are drawn
    log-uniformly from 1/8 to 1 of the image side: the sizes of the detector's false boxes, which
    the segmenter must answer with nothing. The mask is dilated once for all of them."""
    mask = as_bool_mask(mask)
    h, w = mask.shape
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((2 * margin + 1,) * 2, np.uint8)) if mask.any() else None
    found = []
    for _ in range(count):
        for _ in range(tries):
            bw = int(np.exp(rng.uniform(np.log(max(w / 8, 8)), np.log(w))))
            bh = int(np.exp(rng.uniform(np.log(max(h / 8, 8)), np.log(h))))
            x0, y0 = int(rng.integers(0, w - bw + 1)), int(rng.integers(0, h - bh + 1))
            if grown is None or not grown[y0:y0 + bh, x0:x0 + bw].any():
                found.append(np.array([x0, y0, x0 + bw, y0 + bh], np.float32))
                break
    return found


def negative_box(mask: np.ndarray, rng: np.random.Generator, tries: int = 20, margin: int = 3
                 ) -> np.ndarray | None:
    """One box of :func:`negative_boxes`, or ``None`` when ``tries`` draws found none."""
    found = negative_boxes(mask, rng, 1, tries, margin)
    return found[0] if found else None


def jitter_boxes(
    boxes: Any,
    rng: np.random.Generator,
    *,
    scale: float = 0.1,
    max_shift: float = 20.0,
    image_size: tuple[int, int] | None = None,
    min_size: float = 1.0,
) -> np.ndarray:
    """Randomly perturb box prompts for segmenter training.

    Each coordinate moves by Gaussian noise with standard deviation ``scale``
    times the box side along its axis, clipped to ``+-max_shift`` pixels (the
    noise SAM was trained with: 10 % of the side, at most 20 px). Boxes are
    then clipped to the image and kept at least ``min_size`` wide and high.

    Args:
        boxes: ``(K, 4)`` xyxy.
        rng: a ``numpy.random.Generator``; the same state gives the same boxes.
        image_size: ``(H, W)`` to clip to, or None for no clipping.

    Returns:
        A new ``(K, 4)`` float32 array.
    """
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if scale < 0 or max_shift < 0 or min_size <= 0:
        raise InputError("scale and max_shift must be >= 0 and min_size > 0")
    b = as_boxes(boxes).copy()
    if len(b) == 0:
        return b
    side = np.stack([b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]] * 2, axis=1)
    noise = rng.standard_normal(b.shape).astype(np.float32) * side * np.float32(scale)
    b += np.clip(noise, -max_shift, max_shift)
    x0 = np.minimum(b[:, 0], b[:, 2])
    x1 = np.maximum(b[:, 0], b[:, 2])
    y0 = np.minimum(b[:, 1], b[:, 3])
    y1 = np.maximum(b[:, 1], b[:, 3])
    if image_size is not None:
        h, w = image_size
        if min_size > w or min_size > h:
            raise InputError(f"image_size {image_size} is smaller than min_size {min_size}")
        x0, x1 = np.clip(x0, 0, w), np.clip(x1, 0, w)
        y0, y1 = np.clip(y0, 0, h), np.clip(y1, 0, h)
    # Grow degenerate boxes about their centre, then shift them back inside.
    for lo, hi, limit in ((x0, x1, None if image_size is None else image_size[1]),
                          (y0, y1, None if image_size is None else image_size[0])):
        short = (hi - lo) < min_size
        c = (lo + hi) / 2
        lo[short] = c[short] - min_size / 2
        hi[short] = c[short] + min_size / 2
        if limit is not None:
            under = lo < 0
            hi[under] -= lo[under]
            lo[under] = 0
            over = hi > limit
            lo[over] -= hi[over] - limit
            hi[over] = limit
    return np.stack([x0, y0, x1, y1], axis=1).astype(np.float32)


__all__ = [
    "DEFAULT_MERGE_GAP",
    "DEFAULT_MIN_AREA",
    "GT_PROMPT_MODES",
    "label_cracks",
    "boxes_from_labels",
    "label_bounds",
    "mask_to_boxes",
    "gt_box_prompts",
    "jitter_boxes",
    "negative_box",
    "negative_boxes",
]
