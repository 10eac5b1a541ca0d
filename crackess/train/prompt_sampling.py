"""Point prompts sampled from the errors of a prediction (SAM's interactive training loop).

SAM is trained by prompting with a box, then adding, round after round, a
point drawn uniformly from the error of the previous prediction: positive
where crack was missed, negative where background was called crack. A
decoder trained on boxes alone never learns what a point means, so CMRM's
points change nothing; these rounds teach it.

Frames: every map is ``(B, 1, S, S)`` in a crop's model frame; points are
``(x, y)`` model pixels (pixel centres at ``+0.5``).
"""

from __future__ import annotations

import torch


def sample_error_points(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None,
                        generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """One point per sample, uniform over the prediction's error region.

    Args:
        pred: ``(B, 1, S, S)`` bool prediction (or logits; ``> 0`` is crack).
        target: ``(B, 1, S, S)`` ground truth (``> 0.5`` is crack).
        valid: optional ``(B, 1, S, S)`` bool where points may fall (e.g. the crop's image area).
        generator: for reproducible draws.

    Returns:
        ``points (B, 1, 2)`` float model-frame xy and ``labels (B, 1)`` long: 1 on a missed
        crack pixel, 0 on a false crack pixel, -1 (point unused, at 0, 0) when the
        prediction has no error.
    """
    p = pred > 0 if pred.dtype != torch.bool else pred
    t = target > 0.5
    fn, fp = t & ~p, p & ~t
    err = fn | fp
    if valid is not None:
        err = err & valid
    b, _, h, w = err.shape
    flat = err.reshape(b, h * w).float()
    has = flat.sum(1) > 0
    # samples without errors draw from a uniform dummy and are labelled -1 below
    weights = torch.where(has[:, None], flat, torch.ones_like(flat))
    idx = torch.multinomial(weights, 1, generator=generator)[:, 0]
    ys, xs = idx // w, idx % w
    lab = fn.reshape(b, h * w).gather(1, idx[:, None])[:, 0].long()
    lab = torch.where(has, lab, torch.full_like(lab, -1))
    pts = torch.stack([xs.float() + 0.5, ys.float() + 0.5], dim=-1)
    pts = torch.where((lab >= 0)[:, None], pts, torch.zeros_like(pts))
    return pts[:, None], lab[:, None]


def oracle_points(pred: torch.Tensor, target: torch.Tensor, count: int, valid: torch.Tensor | None = None,
                  generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``count`` points from the ground-truth errors of one prediction, half positive
    (missed crack) and half negative (false crack) where both exist.

    Returns ``points (B, count, 2)`` and ``labels (B, count)`` (-1 where a kind of error is absent).
    """
    p = pred > 0 if pred.dtype != torch.bool else pred
    t = target > 0.5
    fn, fp = t & ~p, p & ~t
    if valid is not None:
        fn, fp = fn & valid, fp & valid
    pts, labs = [], []
    for i in range(count):
        region = fn if i % 2 == 0 else fp
        # a point of one kind is drawn from a map whose only error is of that kind
        fake_pred = region if i % 2 == 1 else torch.zeros_like(region)
        fake_target = region if i % 2 == 0 else torch.zeros_like(region, dtype=torch.float32)
        pt, lb = sample_error_points(fake_pred, fake_target.float(), None, generator)
        pts.append(pt)
        labs.append(lb)
    return torch.cat(pts, 1), torch.cat(labs, 1)


__all__ = ["sample_error_points", "oracle_points"]
