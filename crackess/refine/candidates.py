"""CMRM step 5, Algorithm 2: ``n - 1`` slice-centre points inside each component's bounding rectangle.

The rule, written once here: a rectangle ``(x, y, w, h)`` wider than tall is cut by the columns
``x + i * (w // n)``, otherwise by the rows ``y + i * (h // n)``, ``i = 1 .. n - 1``
(:func:`slice_step`, :func:`slices_are_columns`). Along each slice of the eroded map, the
centres of the foreground runs are ``run[len(run) // 2]``, and the slice's point is the middle
centre, ``C[len(C) // 2]``; a slice with no foreground gives no point.

Two forms: :func:`slice_points_cv` (NumPy, one rectangle; the reference and the OpenCV engine)
and :func:`slice_candidates` (tensor, every component slot of a batch at once, fixed shapes; the
tensor engine and exported graphs). ``tests/refine/test_cmrm_steps.py`` binds them together.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import torch

from ._scan import positions, prefix_sum, run_lengths, shift_fill
from .components import Components

DEFAULT_SLICES = 4

_Extent = TypeVar("_Extent", int, torch.Tensor)


def slice_step(extent: _Extent, n: int) -> _Extent:
    """Spacing of the ``n - 1`` slices across an extent of ``extent`` pixels: ``extent // n``."""
    if isinstance(extent, torch.Tensor):
        return torch.div(extent, n, rounding_mode="floor")
    return extent // n


def slices_are_columns(w, h):
    """True where a ``w x h`` rectangle is sliced by columns (wider than tall), else by rows."""
    return w > h


# ----------------------------------------------------------------------------- NumPy form
def middle_centres(lines: np.ndarray) -> list[int | None]:
    """For each row of ``lines (S, L)`` (0/1), the middle one of its run centres (``None`` for an
    all-zero row): the run edges of all slices of a rectangle at once."""
    s, n = lines.shape
    pad = np.zeros((s, n + 2), np.int8)
    pad[:, 1:-1] = lines
    rows, cols = np.nonzero(np.diff(pad, axis=1))       # row-major: each row's edges in order
    out: list[int | None] = [None] * s
    if rows.size == 0:
        return out
    bounds = np.searchsorted(rows, np.arange(s + 1))
    for i in range(s):
        e = cols[bounds[i]:bounds[i + 1]]
        if e.size:
            j = (e.size // 2) // 2                                      # the middle run, C[len(C) // 2]
            out[i] = int(e[2 * j] + (e[2 * j + 1] - e[2 * j]) // 2)   # its centre, run[len(run) // 2]
    return out


def slice_points_cv(eroded: np.ndarray, rect: tuple[int, int, int, int],
                    n: int = DEFAULT_SLICES) -> list[tuple[int, int]]:
    """Algorithm 2 for one rectangle ``(x, y, w, h)`` of an ``(H, W)`` 0/1 map: up to ``n - 1``
    points ``(x, y)`` in map pixels."""
    x, y, w, h = rect
    pts: list[tuple[int, int]] = []
    if slices_are_columns(w, h):
        at = [x + i * slice_step(w, n) for i in range(1, n)]
        for cx, cy in zip(at, middle_centres(np.asarray(eroded[y:y + h, at]).T)):
            if cy is not None:
                pts.append((cx, y + cy))
    else:
        at = [y + i * slice_step(h, n) for i in range(1, n)]
        for row, centre in zip(at, middle_centres(np.asarray(eroded[at, x:x + w]))):
            if centre is not None:
                pts.append((x + centre, row))
    return pts


# ----------------------------------------------------------------------------- tensor form
def middle_run_centre(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Run centres plus ``C[len(C) // 2]`` on ``(..., L)`` 0/1 slices.

    Returns ``(position (...), found (...) bool, one_hot (..., L))``. The runs are numbered by a
    prefix count of their first pixels; the middle one, number ``len(C) // 2 + 1``, is read off
    its first and last pixel, and its centre is ``run[len(run) // 2]``. One prefix count instead
    of two run-length scans: a third of the shifts.
    """
    on = (v > 0.5).float()
    starts = on * (1.0 - shift_fill(on, 1, -1, 0.0))                 # the first pixel of each run
    ends = on * (1.0 - shift_fill(on, -1, -1, 0.0))                  # the last
    run_no = prefix_sum(starts, -1)                                  # 1, 2, ... from each run's start on
    total = run_no[..., -1:]
    middle = (run_no == torch.floor(total / 2.0) + 1.0).float()       # the middle run and the gap after it
    pos = positions(v, -1)
    first = (middle * starts * pos).sum(-1)
    last = (middle * ends * pos).sum(-1)
    centre = first + torch.floor((last - first + 1.0) / 2.0)
    found = total[..., 0] > 0
    return centre, found, (pos == centre[..., None]).float() * found[..., None].float()


@dataclass
class Candidates:
    """Candidate points of a batch of maps: ``xy (B, Q, 2)`` mask pixels ``(x, y)``, ``valid (B, Q)``;
    ``soft_xy (B, Q, 2)``: the differentiable coordinates of soft kernel selection, or ``None``."""

    xy: torch.Tensor
    valid: torch.Tensor
    soft_xy: torch.Tensor | None = None


def slice_candidates(eroded: torch.Tensor, comps: Components, n: int = DEFAULT_SLICES,
                     soft: torch.Tensor | None = None) -> Candidates:
    """Algorithm 2 for every component slot: ``(B, C * (n - 1))`` candidates.

    ``eroded`` is ``(B, H, W)`` 0/1. With ``soft`` (``(B, H, W)`` in [0, 1],
    whose 0.5 threshold is ``eroded``) the along-slice coordinate is also
    given as the soft-map centroid of the chosen run (``soft_xy``), which
    is differentiable with respect to ``soft``.
    """
    bsz, h, w = eroded.shape
    c = comps.valid.shape[1]
    i = torch.arange(1, n, device=eroded.device).float().reshape(1, 1, n - 1)
    horiz = slices_are_columns(comps.w, comps.h)[:, :, None]
    col = comps.x[:, :, None] + i * slice_step(comps.w, n)[:, :, None]  # (B, C, n-1) column of a vertical slice
    row = comps.y[:, :, None] + i * slice_step(comps.h, n)[:, :, None]  # row of a horizontal slice
    q = c * (n - 1)
    xs = torch.arange(w, device=eroded.device).float()
    ys = torch.arange(h, device=eroded.device).float()
    # Every slice lies inside its rectangle, so inside the map (empty slots: column / row 0).
    col_at = col.reshape(bsz, q, 1).long().expand(bsz, q, h)
    row_at = row.reshape(bsz, q, 1).long().expand(bsz, q, w)
    er = eroded.float()
    col_vals = torch.gather(er.transpose(1, 2), 1, col_at)                     # (B, Q, H)
    row_vals = torch.gather(er, 1, row_at)                                     # (B, Q, W)
    y0 = comps.y[:, :, None].expand(-1, -1, n - 1).reshape(bsz, q, 1)
    hh = comps.h[:, :, None].expand(-1, -1, n - 1).reshape(bsz, q, 1)
    x0 = comps.x[:, :, None].expand(-1, -1, n - 1).reshape(bsz, q, 1)
    ww = comps.w[:, :, None].expand(-1, -1, n - 1).reshape(bsz, q, 1)
    col_vals = col_vals * ((ys >= y0) & (ys < y0 + hh)).float()
    row_vals = row_vals * ((xs >= x0) & (xs < x0 + ww)).float()
    ypos, yfound, yoh = middle_run_centre(col_vals)
    xpos, xfound, xoh = middle_run_centre(row_vals)
    hz = horiz.expand(-1, -1, n - 1).reshape(bsz, q)
    px = torch.where(hz, col.reshape(bsz, q), xpos)
    py = torch.where(hz, ypos, row.reshape(bsz, q))
    found = (hz & yfound) | (~hz & xfound)
    valid = found & comps.valid[:, :, None].expand(-1, -1, n - 1).reshape(bsz, q)
    xy = torch.stack([px, py], dim=-1)
    soft_xy = None
    if soft is not None:
        sf = soft.float()
        scol = torch.gather(sf.transpose(1, 2), 1, col_at)
        srow = torch.gather(sf, 1, row_at)
        sy = _run_centroid(col_vals, yoh, scol, ys)
        sx = _run_centroid(row_vals, xoh, srow, xs)
        soft_xy = torch.stack([torch.where(hz, px, sx), torch.where(hz, sy, py)], dim=-1)
    return Candidates(xy=xy, valid=valid, soft_xy=soft_xy)


def _run_centroid(hard: torch.Tensor, one_hot: torch.Tensor, soft: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Soft-map centroid over the run of ``hard`` that contains the one-hot position."""
    a, b = run_lengths(hard)
    p = (one_hot * pos).sum(-1, keepdim=True)
    start = p - ((one_hot * a).sum(-1, keepdim=True) - 1)
    end = p + ((one_hot * b).sum(-1, keepdim=True) - 1)
    win = ((pos >= start) & (pos <= end)).float() * soft
    return (win * pos).sum(-1) / win.sum(-1).clamp(min=1e-6)


__all__ = ["DEFAULT_SLICES", "slice_step", "slices_are_columns", "middle_centres", "slice_points_cv",
           "middle_run_centre", "Candidates", "slice_candidates"]
