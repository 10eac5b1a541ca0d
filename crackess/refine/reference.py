"""The paper's CMRM point extraction, written as Algorithms 1 and 2 read: one crop at a time.

NumPy/OpenCV, a Python loop over contours, composed from the OpenCV form of each step
(:mod:`.erosion`, :mod:`.components`, :mod:`.candidates`, :mod:`.selection`). This is the oracle
that the batched tensor engine is tested against, and the baseline of ``crackess bench cmrm``.

Where the paper leaves a choice open, the steps make it explicitly (all listed in ``docs/cmrm.md``):

* ``I_diff = M - M'`` is the saturating difference ``M AND NOT M'`` (what
  ``cv2.subtract`` gives on 0/255 masks), i.e. pixels the first mask has and
  the re-segmentation dropped: candidate false positives.
* Both maps are eroded with the same elliptical kernel.
* Contours are external contours (``RETR_EXTERNAL``); "area" is
  ``cv2.contourArea`` and a contour is kept when it is **greater** than ``m``.
* Algorithm 2 uses ``n = 4`` slices, i.e. ``n - 1 = 3`` points per contour,
  read from the whole eroded map inside the contour's bounding rectangle.
  A slice with no foreground gives no point.
* Point selection per map: 1 point = the random point ``P``; 2 points =
  ``P`` and the candidate farthest from it (``P'``); 3 points = those and
  the candidate whose distance to the nearer of the two is largest.
* Deterministic mode (``rng=None``): ``P`` is the candidate with the
  smallest linear index ``y * W + x``; every arg-max breaks ties by the
  smallest linear index too.
* The refinement runs when either map gave a point; otherwise ``R = M``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .candidates import DEFAULT_SLICES, slice_points_cv
from .components import DEFAULT_MIN_AREA, component_rects_cv, stack_maps
from .erosion import erode_ellipse_cv
from .selection import select_points


def candidate_points(eroded: np.ndarray, min_area: float = DEFAULT_MIN_AREA,
                     n: int = DEFAULT_SLICES) -> list[tuple[int, int]]:
    """Lines 6-14 of Algorithm 1: Algorithm 2's points of every external contour with area > ``min_area``."""
    (rects,) = component_rects_cv(stack_maps(np.asarray(eroded, np.uint8)[None]), min_area)
    return [p for r in rects for p in slice_points_cv(eroded, r, n)]


@dataclass
class ReferenceResult:
    """Prompts for the second decoder pass, in crop pixels ``(x, y)``."""

    points: np.ndarray        # (P, 2) int
    labels: np.ndarray        # (P,) int, 0 negative (from I_diff), 1 positive (from I_inter)
    diff_eroded: np.ndarray   # (H, W) uint8 0/1
    inter_eroded: np.ndarray  # (H, W) uint8 0/1

    @property
    def refine(self) -> bool:
        return len(self.points) > 0


def reference_cmrm_points(m: np.ndarray, m2: np.ndarray, kernel_size: int, points_per_set: int = 2,
                          min_area: float = DEFAULT_MIN_AREA, n: int = DEFAULT_SLICES,
                          rng: np.random.Generator | None = None) -> ReferenceResult:
    """Algorithm 1 up to the second SAM call, for one crop.

    Args:
        m: ``(H, W)`` initial mask ``M`` cropped from the scaled full image (bool or 0/1).
        m2: ``(H, W)`` mask ``M'`` from re-segmenting the crop.
        kernel_size: odd elliptical kernel size (3..31).
        points_per_set: 1, 2 or 3 points per map (the 2-, 4- and 6-point variants).
    """
    a = (np.asarray(m) > 0).astype(np.uint8)
    b = (np.asarray(m2) > 0).astype(np.uint8)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"M and M' must be equal (H, W) masks, got {a.shape} and {b.shape}")
    diff = erode_ellipse_cv(a & (1 - b), kernel_size)
    inter = erode_ellipse_cv(a & b, kernel_size)
    w = a.shape[1]
    neg = select_points(candidate_points(diff, min_area, n), points_per_set, w, rng)
    pos = select_points(candidate_points(inter, min_area, n), points_per_set, w, rng)
    pts = np.asarray(neg + pos, dtype=np.int64).reshape(-1, 2)
    labels = np.asarray([0] * len(neg) + [1] * len(pos), dtype=np.int64)
    return ReferenceResult(pts, labels, diff, inter)


__all__ = ["candidate_points", "reference_cmrm_points", "ReferenceResult"]
