"""Per-crack measurements from a binary mask: length, width, orientation.

Definitions (pixel frame of the mask, pixel ``(r, c)`` covering
``[c, c+1] x [r, r+1]``):

- **Instance**: an 8-connected component of the mask, or a group of them
  when ``merge_gap > 0`` (the crack rule of :mod:`crackess.data.boxes`).
  Components smaller than ``min_area`` pixels are left out.
- **Skeleton**: Zhang-Suen thinning (our vectorised implementation), then
  removal of staircase corners: a pixel whose two 4-neighbours at a right
  angle are also diagonal neighbours of each other is dropped when that keeps
  its neighbourhood connected, so the skeleton is one pixel thin under
  8-connectivity. Zhang-Suen erases 2x2 blocks entirely; an instance whose
  skeleton vanishes keeps its most interior pixel.
- **Length** (``length_px``): the skeleton as a graph of 8-neighbours, each
  horizontal or vertical link 1, each diagonal link sqrt(2) (a diagonal is
  not counted where a 4-path already joins its two ends), plus, at each
  endpoint, the distance from that pixel's centre to the crack's edge
  (``dt - 0.5``), since thinning stops about half a width short of each tip.
  An isolated skeleton pixel adds ``2 * (dt - 0.5)``. This is exact for
  straight cracks at 0, 45 and 90 degrees; in between, 8-neighbour steps
  overestimate by up to 8 % (22.5 degrees), about 5 % on average over
  directions. Branches count in full: the length is the total of all
  branches, not of the longest path.
- **Width**: ``dt`` is the Euclidean distance transform (OpenCV, exact
  mask), the distance from a pixel's centre to the nearest background pixel's
  centre; the local width at a skeleton pixel is ``2 * dt - 1``, the number of
  crack pixels across a straight crack of odd width. ``max_width_px`` and
  ``mean_width_px`` are the maximum and mean over skeleton pixels. Even
  widths read one pixel narrow (the skeleton sits off-centre); widths are
  quantised to about one pixel either way.
- **Orientation** (``orientation_deg``): the principal axis of the
  instance's pixel centres, in degrees in ``[0, 180)``, counter-clockwise
  from the image's +x axis as seen on screen (0 = horizontal, 90 = vertical,
  45 = rising to the right). ``elongation = 1 - lambda_min / lambda_max`` of
  the same covariance says how meaningful it is (0 for a disc or ring,
  close to 1 for a straight crack).
- **Box** (``bbox_xyxy``): as :func:`crackess.data.boxes.mask_to_boxes`,
  exclusive right/bottom edge.
- The image border counts as background: a crack cut by the border is
  measured only inside the image.

Millimetres: with ``mm_per_px`` given, ``*_mm`` fields are the pixel values
times ``mm_per_px`` (``area_mm2`` times its square); otherwise they are None.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any, cast

import cv2
import numpy as np

from ..data.boxes import boxes_from_labels, label_cracks
from ..data.io import as_bool_mask
from ..errors import InputError

SQRT2 = math.sqrt(2.0)

# Ring order P2..P9 of Zhang & Suen: N, NE, E, SE, S, SW, W, NW as (dr, dc).
_RING = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))


def _build_luts() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    step1 = np.zeros(256, bool)
    step2 = np.zeros(256, bool)
    corner = np.zeros(256, bool)
    for code in range(256):
        p = [(code >> k) & 1 for k in range(8)]  # p[0] = P2 ... p[7] = P9
        b = sum(p)
        a = sum(1 for k in range(8) if p[k] == 0 and p[(k + 1) % 8] == 1)
        p2, p3, p4, p5, p6, p7, p8, p9 = p
        if 2 <= b <= 6 and a == 1:
            step1[code] = p2 * p4 * p6 == 0 and p4 * p6 * p8 == 0
            step2[code] = p2 * p4 * p8 == 0 and p2 * p6 * p8 == 0
        # Staircase corner: two 4-neighbours at a right angle (N&E, E&S, S&W, W&N),
        # at least two neighbours, and the neighbours stay one 8-connected group without us.
        right_angle = (p2 and p4) or (p4 and p6) or (p6 and p8) or (p8 and p2)
        if right_angle and b >= 2 and _ring_groups(p) == 1:
            corner[code] = True
    return step1, step2, corner


def _ring_groups(p: list[int]) -> int:
    on = [k for k in range(8) if p[k]]
    parent = {k: k for k in on}

    def find(k: int) -> int:
        while parent[k] != k:
            k = parent[k]
        return k

    for i in on:
        for j in on:
            if i < j and max(abs(_RING[i][0] - _RING[j][0]), abs(_RING[i][1] - _RING[j][1])) <= 1:
                parent[find(i)] = find(j)
    return len({find(k) for k in on})


_STEP1, _STEP2, _CORNER = _build_luts()


def _codes_at(flat: np.ndarray, idx: np.ndarray, width: int) -> np.ndarray:
    """8-bit ring codes at flat indices ``idx`` of a zero-padded image of row length ``width``."""
    code = np.zeros(idx.shape, np.uint8)
    for k, (dr, dc) in enumerate(_RING):
        code |= flat[idx + (dr * width + dc)].astype(np.uint8) << k
    return code


_CORNER_DIRS = []
for _a, _b in ((0, 2), (2, 4), (4, 6), (6, 0)):  # N&E, E&S, S&W, W&N as ring bits
    _codes = np.arange(256)
    _CORNER_DIRS.append(_CORNER & (((_codes >> _a) & 1) == 1) & (((_codes >> _b) & 1) == 1))
del _a, _b, _codes


def _thin_padded(s: np.ndarray) -> np.ndarray:
    """Zhang-Suen on a bool image whose 1-pixel border is background (modified in place).

    Works on the flat indices of foreground pixels only, so the cost follows
    the crack area, not the image area.
    """
    width = s.shape[1]
    flat = s.reshape(-1)  # a view: writes go to s
    fg = np.flatnonzero(flat)
    while fg.size:
        changed = False
        for lut in (_STEP1, _STEP2):
            kill = lut[_codes_at(flat, fg, width)]
            if kill.any():
                flat[fg[kill]] = False
                fg = fg[~kill]
                changed = True
        if not changed:
            break
    # Corner removal in 8 passes (4 right-angle directions x 2 checkerboard
    # parities), so no two 4-adjacent pixels are removed at once.
    while fg.size:
        changed = False
        for lut in _CORNER_DIRS:
            for par in (0, 1):
                odd = ((fg // width + fg % width) & 1) == par
                cand = fg[odd]
                kill = lut[_codes_at(flat, cand, width)]
                if kill.any():
                    flat[cand[kill]] = False
                    fg = np.setdiff1d(fg, cand[kill], assume_unique=True)
                    changed = True
        if not changed:
            break
    return s


def skeletonize(mask: Any) -> np.ndarray:
    """One-pixel-thin skeleton of a binary mask (rule in the module docstring).

    Args:
        mask: ``(H, W)`` bool-like.

    Returns:
        ``(H, W)`` bool skeleton, a subset of the mask. Components that
        thinning erases entirely (2x2 blocks) are *not* restored here; the
        measurement functions do that per instance.
    """
    m = as_bool_mask(mask)
    s = np.pad(m, 1)
    return _thin_padded(s)[1:-1, 1:-1].copy()


def _links(skel: np.ndarray) -> tuple[int, int]:
    """Numbers of 4-links and of diagonal links not bridged by a 4-path."""
    s = skel
    n4 = int(np.count_nonzero(s[:, :-1] & s[:, 1:]) + np.count_nonzero(s[:-1, :] & s[1:, :]))
    a, b, c, d = s[:-1, :-1], s[:-1, 1:], s[1:, :-1], s[1:, 1:]  # TL, TR, BL, BR
    nd = int(np.count_nonzero(a & d & ~b & ~c) + np.count_nonzero(b & c & ~a & ~d))
    return n4, nd


def skeleton_length(skel: np.ndarray, dt: np.ndarray | None = None) -> float:
    """Length in pixels of a skeleton (module docstring), tip correction when ``dt`` is given.

    Args:
        skel: ``(H, W)`` bool skeleton.
        dt: ``(H, W)`` float distance transform of the crack, or None to skip
            the endpoint correction.
    """
    s = as_bool_mask(skel, name="skeleton")
    n4, nd = _links(s)
    length = n4 + SQRT2 * nd
    if dt is not None:
        p = np.pad(s, 1)
        nb = sum(p[1 + dr:p.shape[0] - 1 + dr, 1 + dc:p.shape[1] - 1 + dc].astype(np.int8) for dr, dc in _RING)
        tip = np.clip(dt - 0.5, 0.0, None)
        length += float(tip[s & (nb == 1)].sum()) + 2.0 * float(tip[s & (nb == 0)].sum())
    return float(length)


@dataclass(frozen=True)
class CrackMeasurement:
    """Measurements of one crack instance (definitions in the module docstring).

    Pixel quantities are in the mask's pixel frame; ``*_mm`` fields are None
    unless ``mm_per_px`` was given.
    """

    index: int
    area_px: int
    bbox_xyxy: tuple[float, float, float, float]
    length_px: float
    max_width_px: float
    mean_width_px: float
    orientation_deg: float
    elongation: float
    mm_per_px: float | None = None
    length_mm: float | None = None
    max_width_mm: float | None = None
    mean_width_mm: float | None = None
    area_mm2: float | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["bbox_xyxy"] = list(self.bbox_xyxy)
        return d


MAX_MM_PER_PX = 1000.0   # one metre per pixel; far coarser than any crack survey, and far from overflow


def check_mm_per_px(mm_per_px: Any) -> float | None:
    """The ground sampling distance in mm per pixel, in ``(0, 1000]``, or ``None``.

    The cap keeps every length, width and area finite (``1e308`` mm per pixel would make them
    infinite, which JSON cannot hold)."""
    if mm_per_px is None:
        return None
    if isinstance(mm_per_px, bool) or not isinstance(mm_per_px, (int, float, np.floating, np.integer)):
        raise InputError(f"mm_per_px must be a positive number or None, got {mm_per_px!r}")
    v = float(mm_per_px)
    if not (math.isfinite(v) and 0 < v <= MAX_MM_PER_PX):
        raise InputError(f"mm_per_px must be a positive finite number up to {MAX_MM_PER_PX:g} mm per pixel, "
                         f"got {mm_per_px!r}")
    return v



def _orientation(ys: np.ndarray, xs: np.ndarray) -> tuple[float, float]:
    if len(xs) < 2:
        return 0.0, 0.0
    x = xs.astype(np.float64)
    y = -ys.astype(np.float64)  # screen "up" is positive, so angles read counter-clockwise
    cov = np.cov(np.stack([x, y]))
    evals, evecs = np.linalg.eigh(cov)
    lo, hi = float(max(evals[0], 0.0)), float(evals[1])
    if hi <= 0:
        return 0.0, 0.0
    vx, vy = evecs[:, 1]
    angle = math.degrees(math.atan2(vy, vx)) % 180.0
    if angle >= 180.0 - 1e-9:
        angle = 0.0
    return angle, 1.0 - lo / hi


def _measure_crop(inst: np.ndarray, index: int, box: np.ndarray, mm: float | None) -> CrackMeasurement:
    """``inst``: bool crop of one instance, padded with one background pixel all round."""
    dt = cv2.distanceTransform(inst.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    skel = _thin_padded(inst.copy())
    if not skel.any():
        r, c = np.unravel_index(int(np.argmax(dt)), dt.shape)
        skel[r, c] = True
    length = skeleton_length(skel, dt)
    widths = 2.0 * dt[skel] - 1.0
    ys, xs = np.nonzero(inst)
    angle, elong = _orientation(ys, xs)
    area = int(len(xs))
    m = CrackMeasurement(
        index=index,
        area_px=area,
        bbox_xyxy=cast("tuple[float, float, float, float]", tuple(float(v) for v in box)),  # box is one (4,) row
        length_px=length,
        max_width_px=float(widths.max()),
        mean_width_px=float(widths.mean()),
        orientation_deg=angle,
        elongation=elong,
    )
    if mm is None:
        return m
    return replace(m, mm_per_px=mm, length_mm=length * mm, max_width_mm=m.max_width_px * mm,
                   mean_width_mm=m.mean_width_px * mm, area_mm2=area * mm * mm)


def measure_labels(labels: np.ndarray, n: int, *, mm_per_px: float | None = None) -> list[CrackMeasurement]:
    """Measure labels ``1..n`` of an ``(H, W)`` integer label image (e.g. from
    :func:`crackess.data.boxes.label_cracks`). Returns one measurement per label, in label order."""
    if not isinstance(labels, np.ndarray) or labels.ndim != 2 or labels.dtype.kind not in "iu":
        raise InputError("labels must be an (H, W) integer numpy array")
    mm = check_mm_per_px(mm_per_px)
    boxes = boxes_from_labels(labels, n)
    out = []
    for i in range(n):
        x0, y0, x1, y1 = (int(v) for v in boxes[i])
        crop = np.pad(labels[y0:y1, x0:x1] == i + 1, 1)
        out.append(_measure_crop(crop, i + 1, boxes[i], mm))
    return out


def measure_cracks(mask: Any, *, mm_per_px: float | None = None, merge_gap: int = 0,
                   min_area: int = 1) -> list[CrackMeasurement]:
    """Measure every crack instance of a binary mask.

    Args:
        mask: ``(H, W)`` bool-like crack mask.
        mm_per_px: ground sampling distance; fills the ``*_mm`` fields.
        merge_gap: join fragments closer than this many background pixels
            into one instance (0: each 8-connected component is one).
        min_area: leave out instances smaller than this, in pixels.

    Returns:
        One :class:`CrackMeasurement` per instance, in raster order of each
        instance's first pixel; an empty list for an empty mask.
    """
    labels, n = label_cracks(mask, merge_gap=merge_gap, min_area=min_area)
    return measure_labels(labels, n, mm_per_px=mm_per_px)


__all__ = [
    "CrackMeasurement",
    "skeletonize",
    "skeleton_length",
    "measure_labels",
    "measure_cracks",
    "check_mm_per_px",
    "MAX_MM_PER_PX",
]
