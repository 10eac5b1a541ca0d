"""The paper's CMRM point extraction, written as Algorithms 1 and 2 read.

NumPy/OpenCV, one crop at a time, a Python loop over contours. This is the
oracle that the batched tensor version (:mod:`crackess.refine.cmrm`) is
tested against, and the baseline of ``crackess bench cmrm``.

Where the paper leaves a choice open, this module makes it explicitly (all
listed in ``docs/cmrm.md``):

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
from functools import lru_cache

import cv2
import numpy as np

KERNEL_SIZES = tuple(range(3, 32, 2))  # the 15 odd sizes 3..31 (Eq. 6 with n = 15)
DEFAULT_MIN_AREA = 50
DEFAULT_SLICES = 4


def ellipse_kernel(size: int) -> np.ndarray:
    """OpenCV's elliptical structuring element, ``(size, size)`` uint8 0/1."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (int(size), int(size)))


@lru_cache(maxsize=None)
def _kernel(size: int) -> np.ndarray:
    # built once per size: the OpenCV engine erodes every crop of every frame
    return ellipse_kernel(size)


def erode_ellipse(mask: np.ndarray, size: int) -> np.ndarray:
    """Erode a 0/1 uint8 map; pixels outside the image never erode (OpenCV's default border)."""
    return cv2.erode(np.asarray(mask, dtype=np.uint8), _kernel(int(size)))


def find_centers(values: np.ndarray) -> list[int]:
    """Centres of the runs of non-zero entries of a 1-D array (``run[len(run) // 2]``)."""
    idx = np.flatnonzero(values)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) != 1) + 1
    return [int(run[len(run) // 2]) for run in np.split(idx, breaks)]


def extract_points(image: np.ndarray, x: int, y: int, w: int, h: int, n: int = DEFAULT_SLICES) -> list[tuple[int, int]]:
    """Algorithm 2: ``n - 1`` slice-centre points inside the rectangle ``(x, y, w, h)``."""
    pts: list[tuple[int, int]] = []
    if w > h:
        step = w // n
        for i in range(1, n):
            cx = x + i * step
            c = find_centers(image[y:y + h, cx])
            if c:
                pts.append((cx, y + c[len(c) // 2]))
    else:
        step = h // n
        for i in range(1, n):
            cy = y + i * step
            c = find_centers(image[cy, x:x + w])
            if c:
                pts.append((x + c[len(c) // 2], cy))
    return pts


def candidate_points(eroded: np.ndarray, min_area: float = DEFAULT_MIN_AREA,
                     n: int = DEFAULT_SLICES) -> list[tuple[int, int]]:
    """Lines 6-14 of Algorithm 1: points of every external contour with area > ``min_area``."""
    contours, _ = cv2.findContours(eroded.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts: list[tuple[int, int]] = []
    for c in contours:
        if cv2.contourArea(c) > min_area:
            x, y, w, h = cv2.boundingRect(c)
            pts += extract_points(eroded, x, y, w, h, n)
    return pts


def select_points(cands: list[tuple[int, int]], count: int, width: int,
                  rng: np.random.Generator | None = None) -> list[tuple[int, int]]:
    """Lines 15-18: a random (or first) point, then the farthest, then the farthest from both."""
    if not cands or count < 1:
        return []
    pts = np.asarray(cands, dtype=np.float64)
    lin = pts[:, 1] * width + pts[:, 0]
    if rng is None:
        order = np.lexsort((np.arange(len(pts)), lin))  # by linear index, stable
        pts, lin = pts[order], lin[order]
        first = 0
    else:
        first = int(rng.integers(len(pts)))
    chosen = [first]
    dmin = ((pts - pts[first]) ** 2).sum(1)
    for _ in range(count - 1):
        # np.argmax takes the first maximum: with rng=None the list is sorted by linear index.
        nxt = int(np.argmax(dmin))
        chosen.append(nxt)
        dmin = np.minimum(dmin, ((pts - pts[nxt]) ** 2).sum(1))
    return [(int(pts[i, 0]), int(pts[i, 1])) for i in chosen]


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
    diff = erode_ellipse(a & (1 - b), kernel_size)
    inter = erode_ellipse(a & b, kernel_size)
    w = a.shape[1]
    neg = select_points(candidate_points(diff, min_area, n), points_per_set, w, rng)
    pos = select_points(candidate_points(inter, min_area, n), points_per_set, w, rng)
    pts = np.asarray(neg + pos, dtype=np.int64).reshape(-1, 2)
    labels = np.asarray([0] * len(neg) + [1] * len(pos), dtype=np.int64)
    return ReferenceResult(pts, labels, diff, inter)


__all__ = ["KERNEL_SIZES", "ellipse_kernel", "erode_ellipse", "find_centers", "extract_points", "candidate_points",
           "select_points", "reference_cmrm_points", "ReferenceResult", "DEFAULT_MIN_AREA", "DEFAULT_SLICES"]
