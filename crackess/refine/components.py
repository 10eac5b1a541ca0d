"""CMRM steps 3-4: label the eroded maps' 8-connected components and measure them.

Two forms of the same step:

* :func:`component_rects_cv` (OpenCV): external contours, ``cv2.contourArea`` > ``min_area``,
  ``cv2.boundingRect``; the reference and the OpenCV engine.
* :func:`component_table` (tensor): labels by min-label propagation
  (:func:`connected_components`, whose round lives in :mod:`crackess.refine.rounds`), then a
  fixed-capacity table of areas (bit-quad counts, equal to the contour area of a component
  without holes) and bounding rectangles; the tensor engine and exported graphs.

Where they can differ: the table keeps at most ``capacity`` components per map (``overflow``
counts the rest), and it counts a component inside the hole of another, which external contours
skip.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ._scan import EXACT_FLOAT, positions, pow2_above, run_lengths_dir
from .rounds import label_rounds, rounds_unrolled

DEFAULT_MIN_AREA = 50


# ----------------------------------------------------------------------------- OpenCV form
def component_rects_cv(tall: np.ndarray, min_area: float = DEFAULT_MIN_AREA
                       ) -> list[list[tuple[int, int, int, int]]]:
    """Bounding rectangles ``(x, y, w, h)`` of the external contours with area > ``min_area``
    of every map of a batch stacked as ``tall (N, H + 1, W)`` uint8 0/1, the last row of each map 0.

    Lines 6-9 of Algorithm 1. One ``cv2.findContours`` call covers the batch: the zero row
    between maps keeps every 8-connected component and external contour inside its own map, and
    each contour goes back to its map by its rows. ``y`` is in the map's own frame. The order
    of a map's rectangles is OpenCV's.
    """
    num, h1, w = tall.shape
    out: list[list[tuple[int, int, int, int]]] = [[] for _ in range(num)]
    if num == 0:
        return out
    contours, _ = cv2.findContours(np.ascontiguousarray(tall, np.uint8).reshape(-1, w), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)
    for c in contours:
        if cv2.contourArea(c) <= min_area:
            continue
        x, y, cw, ch = cv2.boundingRect(c)
        j = y // h1
        out[j].append((x, y - j * h1, cw, ch))
    return out


def stack_maps(maps: np.ndarray) -> np.ndarray:
    """``(N, H, W)`` 0/1 maps -> ``(N, H + 1, W)`` uint8 with a zero row under each, for :func:`component_rects_cv`."""
    n, h, w = maps.shape
    tall = np.zeros((n, h + 1, w), np.uint8)
    tall[:, :h] = maps
    return tall


# ----------------------------------------------------------------------------- tensor form
def _offset_groups(h: int, w: int) -> tuple[int, int] | None:
    """Group counts ``(G_rows, G_cols)`` of the offset scan for ``(h, w)`` maps, or ``None`` when
    its keys could leave the integers float32 holds exactly: every key is below
    ``(G + 1) * (h * w + 1)`` with ``G = L // 2 + 1``, which must not pass ``2**24``
    (true up to about 320 x 320; a 256 x 256 crop uses half of it)."""
    n = h * w
    groups = (h // 2 + 1, w // 2 + 1)
    if (max(groups) + 1) * (n + 1) > EXACT_FLOAT:
        return None
    return groups


def _run_offsets(fg: torch.Tensor, dim: int, groups: int) -> torch.Tensor:
    """Per-pixel offset along ``dim`` that is constant on each foreground run and makes any pixel
    of an earlier run (or an earlier background pixel) compare larger than every pixel of this one.

    A run starting at ``s`` is group ``s // 2``; a background pixel at ``p`` is group ``(p + 1) // 2``
    (the same formula, as its run length is 0). Runs start at least two apart, so an earlier run
    always has a smaller group; an earlier background pixel can share this run's group, but its
    label (``H * W``) is above every foreground label. With ``offset = (G - group) * (H * W + 1)``,
    a plain prefix minimum of ``label + offset`` along the whole line is the prefix minimum of the
    run, and background pixels keep their own key.
    """
    start = positions(fg, dim) - run_lengths_dir(fg, dim, 1) + 1
    group = torch.div(start, 2, rounding_mode="floor")
    n = fg.shape[-1] * fg.shape[-2]
    return (float(groups) - group) * float(n + 1)


def connected_components(fg: torch.Tensor, iterations: int | None = None) -> torch.Tensor:
    """8-connected labels of ``(B, H, W)`` bool maps.

    Each foreground pixel gets the smallest linear index ``y * W + x`` of its
    component (so a component's *root* is the pixel whose label equals its
    own index); background gets ``H * W``.

    One round (:mod:`crackess.refine.rounds`): the minimum label spreads along whole
    horizontal and vertical foreground runs at once (prefix doubling, log2 of the side in
    steps), then through the 3x3 neighbourhood (the diagonal links of 8-connectivity), then
    along pointers (``L = L[L]``). A long thin crack therefore needs about as many rounds as it
    has bends, not as many as it has pixels: real crack masks at 256 x 256 converge in at most
    about 11 rounds (most in 0-4) where plain 3x3 propagation needs about 170 (``docs/cmrm.md``).

    The run minimum is a plain prefix minimum of ``label + offset`` along the whole line, with
    an offset per run that keeps runs apart (:func:`_run_offsets`): two ops a doubling step.
    Maps too large for those keys to stay exact in float32 use a gated minimum instead (four
    ops a step).

    ``iterations=None`` runs until nothing changes (eager use). ``iterations=k`` runs k
    rounds in eager code; an exported graph holds one ONNX ``Loop`` that stops when a round
    changes nothing or after k rounds (the same labels: a converged round is a fixed point),
    or k unrolled rounds under :func:`~crackess.refine.rounds.unrolled_cc_rounds`. Returns
    float32 labels (exact integers below 2**24).
    """
    b, h, w = fg.shape
    n = h * w
    # Broadcast constants only: a full-size constant would be stored in exported graphs once per use.
    idx = torch.arange(n, device=fg.device).float().reshape(1, h, w)
    groups = _offset_groups(h, w)
    bg = (~fg).float() * float(n)                                   # 0 on foreground, H * W on background
    # Per axis: the run term of the forward prefix minimum, and each pixel's run end (linear index).
    # After the forward pass the run's last pixel holds the run's minimum, so one gather there gives
    # every pixel of the run that minimum: what a backward pass would give, at the cost of one op.
    terms, ends = [], []
    for axis, (d, stride) in enumerate(((1, w), (2, 1))):
        ahead = run_lengths_dir(fg, d, -1)                          # run length from here on
        ends.append((idx + (ahead - 1).clamp(min=0) * stride).reshape(b, n).long())
        terms.append(_run_offsets(fg, d, groups[axis]) if groups else run_lengths_dir(fg, d, 1) * -pow2_above(n))
    lab = torch.maximum(idx, bg)
    one_round, rounds = label_rounds(h, w, groups is not None)
    (t0, t1), (e0, e1) = terms, ends

    if iterations is not None:
        if torch.onnx.is_in_onnx_export() and not rounds_unrolled():
            return rounds(lab, bg, t0, e0, t1, e1, int(iterations))
        for _ in range(iterations):
            lab = one_round(lab, bg, t0, e0, t1, e1)
        return lab
    # Eager: keep iterating only the maps that still change (most converge in a few rounds);
    # a map without foreground is labelled already.
    active = torch.arange(b, device=fg.device)[fg.flatten(1).any(1)]
    while active.numel():
        old = lab[active]
        new = one_round(old, bg[active], t0[active], e0[active], t1[active], e1[active])
        lab[active] = new
        active = active[(new != old).flatten(1).any(1)]
    return lab


@dataclass
class Components:
    """Fixed-capacity component table of a batch of maps (mask pixels, ``x`` = column).

    ``valid (B, C)``: slot holds a component with area > ``min_area``;
    ``area (B, C)``: contour area; ``x, y, w, h (B, C)``: bounding rectangle
    as ``cv2.boundingRect``; ``overflow (B,)``: components that did not fit.
    """

    valid: torch.Tensor
    area: torch.Tensor
    x: torch.Tensor
    y: torch.Tensor
    w: torch.Tensor
    h: torch.Tensor
    overflow: torch.Tensor


def _bit_quads(fg: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, H, W)`` bool -> ``(full, three)`` float ``(B, 1, H-1, W-1)``: the 2x2 blocks with all four
    pixels inside, and those with exactly three (the two kinds the bit-quad area counts)."""
    quad = F.avg_pool2d(fg.float()[:, None], 2, stride=1) * 4.0
    return (quad > 3.5).float(), ((quad > 2.5) & (quad < 3.5)).float()


def _area_shares(fg: torch.Tensor) -> torch.Tensor:
    """``(B, H, W)`` bool -> 12 x each foreground pixel's share of its component's bit-quad area.

    A 2x2 block with 4 pixels inside adds 1 to the area and gives 3 (of 12) to each of its
    pixels; one with 3 inside adds 0.5 and gives 2 to each of those 3. Summed over a component
    this is 12 x its area, in integers, so the sum is exact for components below 2**24 / 12
    (about 1.4 M) pixels, far above a 256 x 256 map.
    """
    full, three = _bit_quads(fg)
    share = 3.0 * full + 2.0 * three                                                 # (B, 1, H-1, W-1)
    # every pixel sums the shares of the (up to) four blocks it belongs to
    per_px = F.avg_pool2d(F.pad(share, (1, 1, 1, 1)), 2, stride=1) * 4.0              # (B, 1, H, W)
    return per_px[:, 0] * fg.float()


def _prefix_count(flags: torch.Tensor) -> torch.Tensor:
    """``(B, H, W)`` bool -> ``(B, H, W)`` float: how many set pixels lie at or before each one in
    row-major order (an inclusive cumulative sum over ``y * W + x``).

    Written as two triangular matmuls (within each row, then over the rows' totals) rather than a
    ``CumSum`` over ``H * W``: TensorRT 8.x imports ``CumSum`` as a loop with one iteration per
    element of the axis. 0/1 operands and integer sums below ``2**24``: exact, also with TF32.
    """
    b, h, w = flags.shape
    f = flags.float()
    cols = torch.arange(w, device=flags.device)
    rows = torch.arange(h, device=flags.device)
    upto_col = (cols[:, None] <= cols[None, :]).float()                  # (W, W): x' <= x
    before_row = (rows[:, None] < rows[None, :]).float()                 # (H, H): y' < y
    within = f @ upto_col                                                # (B, H, W)
    rows_before = (within[:, :, -1] @ before_row)[:, :, None]            # (B, H, 1)
    return within + rows_before


def _component_stats_factored(lab: torch.Tensor, root: torch.Tensor, k: int):
    """Area and x0/x1/y1 of the first ``k`` components (in root order) without a ``(B, k, H, W)`` table.

    A pixel's slot is the rank of its root (a cumulative sum over the root map, read at the
    pixel's label), written ``s = 8 * hi + lo``. Membership of slot ``s`` is then the product of
    two one-hot tables, ``hi`` with ``ceil(k / 8)`` planes and ``lo`` with 8, so every statistic is
    a batched matmul of the two: per row and per column of the map the counts of each slot,
    from which the bounds and (weighted by :func:`_area_shares`) the area follow. The tables hold
    ``ceil(k / 8) + 8`` planes instead of ``k``: 12 for 32 slots, with no Equal or Cast over
    ``B x k x H x W`` elements, which is where the exported graph spent its time. Integer-valued
    floats throughout, so the sums are exact.
    """
    b, h, w = lab.shape
    n = h * w
    lo_n = 8
    hi_n = -(-k // lo_n)
    fg = lab < n
    rank = _prefix_count(root).reshape(b, n)
    ptr = torch.clamp(lab, max=n - 1).reshape(b, n).long()
    # background gets a slot past every table row (rank >= 0, so even in a map without components),
    # and needs no mask of its own below
    slot = (torch.gather(rank, 1, ptr) - 1.0).reshape(b, h, w) + (~fg).float() * float(lo_n * hi_n + 1)
    hi = torch.div(slot, lo_n, rounding_mode="floor")
    lo = slot - hi * lo_n
    hi_ids = torch.arange(hi_n, device=lab.device).float()
    lo_ids = torch.arange(lo_n, device=lab.device).float()
    share = _area_shares(fg)                                                           # (B, H, W)

    def one_hot(v: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        # (B, L, M) -> (B, L, len(ids), M): the id axis before the last keeps the Equal a broadcast
        # over an outer axis, several times cheaper in ONNX Runtime than one over the innermost
        return (v[:, :, None, :] == ids.reshape(1, 1, -1, 1)).float()

    # (B, H, hi_n, W) @ (B, H, W, lo_n): per row, the pixel count (and area share) of each slot
    hi_r, lo_r = one_hot(hi, hi_ids), one_hot(lo, lo_ids).transpose(2, 3)
    per_row = (hi_r @ lo_r).reshape(b, h, hi_n * lo_n)[:, :, :k]                       # (B, H, k)
    area = ((hi_r * share[:, :, None, :]) @ lo_r).sum(1).reshape(b, hi_n * lo_n)[:, :k] / 12.0
    # the same per column, from the transposed slot map
    hi_c, lo_c = one_hot(hi.transpose(1, 2), hi_ids), one_hot(lo.transpose(1, 2), lo_ids).transpose(2, 3)
    per_col = (hi_c @ lo_c).reshape(b, w, hi_n * lo_n)[:, :, :k]                       # (B, W, k)
    rows = (per_row > 0.5).float()
    cols = (per_col > 0.5).float()
    ys = torch.arange(h, device=lab.device).float().reshape(1, h, 1)
    xs = torch.arange(w, device=lab.device).float().reshape(1, w, 1)
    y1 = (rows * ys).amax(1)
    x0 = w - (cols * (w - xs)).amax(1)
    x1 = (cols * xs).amax(1)
    return area, x0, x1, y1


def _component_stats_sparse(lab, qlab, qval, root_id, valid):
    """The same statistics in O(H x W): each pixel finds its slot by binary search, then scatter-reduces."""
    b, h, w = lab.shape
    k = root_id.shape[1]
    dev = lab.device

    def slot_of(labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        flat = labels.reshape(b, -1).contiguous()
        pos = torch.searchsorted(root_id.contiguous(), flat).clamp(max=k - 1)
        hit = (torch.gather(root_id, 1, pos) == flat) & torch.gather(valid, 1, pos)
        offset = torch.arange(b, device=dev)[:, None] * k
        return (pos + offset).reshape(-1), hit.reshape(-1)

    qslot, qhit = slot_of(qlab)
    area = torch.zeros(b * k, device=dev).index_add_(0, qslot[qhit], qval.reshape(-1)[qhit]).reshape(b, k)
    pslot, phit = slot_of(lab)
    xs = torch.arange(w, device=dev).float().expand(b, h, w).reshape(-1)
    ys = torch.arange(h, device=dev).float()[:, None].expand(b, h, w).reshape(-1)
    idx, px, py = pslot[phit], xs[phit], ys[phit]
    x0 = torch.full((b * k,), float(w), device=dev).scatter_reduce_(0, idx, px, "amin").reshape(b, k)
    x1 = torch.full((b * k,), -1.0, device=dev).scatter_reduce_(0, idx, px, "amax").reshape(b, k)
    y1 = torch.full((b * k,), -1.0, device=dev).scatter_reduce_(0, idx, py, "amax").reshape(b, k)
    return area, x0, x1, y1


def component_table(fg: torch.Tensor, capacity: int = 32, min_area: float = DEFAULT_MIN_AREA,
                    iterations: int | None = None) -> Components:
    """Label ``(B, H, W)`` bool maps and measure up to ``capacity`` components each.

    Components are taken in the order of their root index (topmost, then
    leftmost pixel). The area is the bit-quad count
    ``#(2x2 blocks fully inside) + 0.5 * #(blocks with 3 pixels inside)``,
    which is the area of the polygon through the centres of the boundary
    pixels, i.e. ``cv2.contourArea`` of the external contour when the
    component has no holes.
    """
    b, h, w = fg.shape
    n = h * w
    lab = connected_components(fg, iterations)
    idx = torch.arange(n, device=fg.device).float().reshape(1, h, w)
    root = fg & (lab == idx)
    score = torch.where(root, float(n) - idx, 0.0).reshape(b, n)
    k = min(capacity, n)
    top, _ = torch.topk(score, k, dim=1)
    valid = top > 0
    root_id = float(n) - top
    if torch.onnx.is_in_onnx_export():
        area, x0, x1, y1 = _component_stats_factored(lab, root, k)
    else:
        # a 2x2 block with 3 or 4 foreground pixels lies in one component: give it that component's label
        full, three = _bit_quads(fg)
        qval = (full + 0.5 * three)[:, 0]                                            # (B, H-1, W-1)
        qlab = -F.max_pool2d(-lab[:, None], 2, stride=1)[:, 0]
        area, x0, x1, y1 = _component_stats_sparse(lab, qlab, qval, root_id, valid)
    y0 = torch.div(root_id, w, rounding_mode="floor")  # the root is the topmost pixel
    keep = valid & (area > min_area)
    zero = 0.0
    overflow = (root.reshape(b, n).sum(1) - valid.sum(1)).clamp(min=0)
    return Components(
        valid=keep, area=area,
        x=torch.where(keep, x0, zero), y=torch.where(keep, y0, zero),
        w=torch.where(keep, x1 - x0 + 1, zero), h=torch.where(keep, y1 - y0 + 1, zero),
        overflow=overflow,
    )



__all__ = ["DEFAULT_MIN_AREA", "component_rects_cv", "stack_maps", "connected_components", "Components",
           "component_table"]
