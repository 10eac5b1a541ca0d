"""CMRM step 6, lines 15-18 of Algorithm 1: choose each map's points among its candidates.

1 point: the first candidate ``P`` (random, or in deterministic mode the one with the smallest
linear index ``y * W + x``); 2 points: ``P`` and the candidate farthest from it; 3 points: those
and the candidate whose distance to the nearer of the two is largest. Every arg-max breaks ties
by the smallest linear index.

Two forms: :func:`select_points` (NumPy, one map's candidate list; the reference and the OpenCV
engine) and :func:`select_candidates` (tensor, a batch of fixed-size candidate sets).
"""

from __future__ import annotations

import numpy as np
import torch

from .candidates import Candidates


def select_points(cands: list[tuple[int, int]], count: int, width: int,
                  rng: np.random.Generator | None = None) -> list[tuple[int, int]]:
    """``count`` of one map's candidates ``(x, y)`` (``width``: the map's width, for linear indices)."""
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


def select_candidates(cands: Candidates, count: int, width: int, generator: torch.Generator | None = None,
                      deterministic: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Lines 15-18 of Algorithm 1 on ``(B, Q)`` candidates -> ``(B, count, 2)`` points, ``(B, count)`` valid.

    First point: smallest linear index (deterministic) or uniform among the
    valid candidates (``generator``). Then ``count - 1`` times the candidate
    farthest from the points chosen so far (max of the min distance); ties
    go to the smallest linear index. Also returns the soft coordinates of
    the chosen candidates when ``cands.soft_xy`` is set.
    """
    xy, valid = cands.xy, cands.valid
    bsz, q = valid.shape
    lin = xy[..., 1] * width + xy[..., 0]
    big = float(2 ** 23)
    if deterministic:
        key = torch.where(valid, lin, big)
        first = _argmin_first(key)
    else:
        u = torch.rand(bsz, q, generator=generator, device=xy.device) if generator is not None else \
            torch.rand(bsz, q, device=xy.device)
        first = torch.where(valid, u, -1.0).argmax(1)
    chosen = [first]
    pts = [_take(xy, first)]
    dmin = ((xy - pts[0][:, None]) ** 2).sum(-1)
    for _ in range(count - 1):
        d = torch.where(valid, dmin, -1.0)
        dmax = d.amax(1, keepdim=True)
        tie = valid & (d == dmax)
        nxt = _argmin_first(torch.where(tie, lin, big))
        chosen.append(nxt)
        p = _take(xy, nxt)
        pts.append(p)
        dmin = torch.minimum(dmin, ((xy - p[:, None]) ** 2).sum(-1))
    any_valid = valid.any(1, keepdim=True).expand(-1, count)
    points = torch.stack(pts, dim=1)
    soft = None
    if cands.soft_xy is not None:
        soft = torch.stack([_take(cands.soft_xy, i) for i in chosen], dim=1)
    return points, any_valid, soft


def _argmin_first(key: torch.Tensor) -> torch.Tensor:
    # Keys are linear indices: equal keys are the same point, so whichever minimum argmin returns is fine.
    return key.argmin(1)


def _take(xy: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    return torch.gather(xy, 1, index[:, None, None].expand(-1, 1, xy.shape[-1]))[:, 0]


__all__ = ["select_points", "select_candidates"]
