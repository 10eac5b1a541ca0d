"""Diagnostics for thin cracks on full frames: is the mask as wide as the crack, and is every crack found?

Dice alone hides two different failures on high-resolution frames: a mask in
the right place but four times too wide scores about 0.4, and so does a mask
that finds half the cracks exactly. These two numbers tell them apart.

- **Width ratio** (:func:`width_samples`): along the ground truth's skeleton
  (:func:`~crackess.metrics.measure.skeletonize`), the true local width
  ``2 * dt - 1`` (``dt`` the distance to the background, as in
  ``docs/metrics.md``) is compared with the predicted mask's local width at
  the nearest predicted skeleton pixel, when one lies within ``tol`` pixels.
  The ratio of the medians over all such skeleton pixels is the width ratio:
  1 is right, 4 means four times too wide. True skeleton pixels with no
  predicted skeleton nearby are misses and count in the component recall.
- **Component recall** (:func:`component_hits`): a ground-truth crack (an
  8-connected component of at least ``min_area`` pixels) is found when at
  least ``frac`` of its skeleton lies within ``tol`` pixels of a predicted
  crack pixel.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from ..data.io import as_bool_mask
from ..errors import InputError
from .measure import skeletonize


def _pair(pred: Any, gt: Any) -> tuple[np.ndarray, np.ndarray]:
    p, g = as_bool_mask(pred, name="pred"), as_bool_mask(gt, name="gt")
    if p.shape != g.shape:
        raise InputError(f"pred and gt must have the same shape, got {p.shape} and {g.shape}")
    return p, g


def _dist_to(mask: np.ndarray) -> np.ndarray:
    """Distance of every pixel to the nearest ``True`` pixel of ``mask`` (inf when it has none)."""
    if not mask.any():
        return np.full(mask.shape, np.inf, np.float32)
    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)


def width_samples(pred: Any, gt: Any, tol: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """True and predicted local widths (pixels) along the ground-truth skeleton.

    Returns two equal-length float arrays: for every true skeleton pixel that has a
    predicted skeleton pixel within ``tol``, the true width there and the predicted
    width at that nearest predicted skeleton pixel.
    """
    p, g = _pair(pred, gt)
    if not g.any() or not p.any():
        return np.zeros(0, np.float32), np.zeros(0, np.float32)
    dt_g = cv2.distanceTransform(g.astype(np.uint8), cv2.DIST_L2, 5)
    dt_p = cv2.distanceTransform(p.astype(np.uint8), cv2.DIST_L2, 5)
    sk_g, sk_p = skeletonize(g), skeletonize(p)
    if not sk_p.any():
        return np.zeros(0, np.float32), np.zeros(0, np.float32)
    # nearest predicted skeleton pixel of every pixel, by a labelled distance transform
    dist, lab_any = cv2.distanceTransformWithLabels((~sk_p).astype(np.uint8), cv2.DIST_L2, 5,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
    # OpenCV returns the labels as int32; the stubs leave the dtype open
    lab = np.asarray(lab_any, dtype=np.int64)
    ys, xs = np.nonzero(sk_p)
    order = np.zeros(int(lab.max()) + 1, np.int64)
    order[lab[ys, xs]] = np.arange(len(ys))
    gy, gx = np.nonzero(sk_g)
    near = dist[gy, gx] <= tol
    gy, gx = gy[near], gx[near]
    j = order[lab[gy, gx]]
    true_w = 2 * dt_g[gy, gx] - 1
    pred_w = 2 * dt_p[ys[j], xs[j]] - 1
    return true_w.astype(np.float32), pred_w.astype(np.float32)


def component_hits(pred: Any, gt: Any, tol: float = 5.0, frac: float = 0.3, min_area: int = 16
                   ) -> tuple[int, int]:
    """``(found, total)`` ground-truth crack components (module docstring for the rule)."""
    p, g = _pair(pred, gt)
    n, lab = cv2.connectedComponents(g.astype(np.uint8), connectivity=8)
    if n <= 1:
        return 0, 0
    near = _dist_to(p) <= tol
    sk = skeletonize(g)
    areas = np.bincount(lab.ravel(), minlength=n)
    sk_count = np.bincount(lab[sk], minlength=n)
    sk_near = np.bincount(lab[sk & near], minlength=n)
    keep = np.arange(n) > 0
    keep &= areas >= min_area
    found = keep & (sk_count > 0) & (sk_near >= frac * np.maximum(sk_count, 1))
    return int(found.sum()), int(keep.sum())


@dataclass
class ThinCrackMetrics:
    """Accumulates the width ratio and the component recall over images (module docstring)."""

    tol_width: float = 3.0
    tol_found: float = 5.0
    frac: float = 0.3
    min_area: int = 16
    true_widths: list = field(default_factory=list)
    pred_widths: list = field(default_factory=list)
    found: int = 0
    total: int = 0

    def update(self, pred: Any, gt: Any) -> None:
        t, p = width_samples(pred, gt, self.tol_width)
        self.true_widths.append(t)
        self.pred_widths.append(p)
        f, n = component_hits(pred, gt, self.tol_found, self.frac, self.min_area)
        self.found += f
        self.total += n

    def compute(self) -> dict[str, float]:
        t = np.concatenate(self.true_widths) if self.true_widths else np.zeros(0)
        p = np.concatenate(self.pred_widths) if self.pred_widths else np.zeros(0)
        ratio = float(np.median(p) / np.median(t)) if len(t) else float("nan")
        return {"width_ratio": ratio, "true_width_median": float(np.median(t)) if len(t) else float("nan"),
                "pred_width_median": float(np.median(p)) if len(p) else float("nan"),
                "width_samples": int(len(t)),
                "component_recall": self.found / self.total if self.total else float("nan"),
                "components": int(self.total)}


__all__ = ["width_samples", "component_hits", "ThinCrackMetrics"]
