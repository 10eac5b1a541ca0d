"""The paper's DiceFocalLoss (Section III-B, Eq. 2-5), on logits.

For one sample with pixels ``i = 1..N``, logits ``x_i``, probabilities
``p_i = sigmoid(x_i)`` and targets ``g_i`` in [0, 1]:

- Focal loss (Eq. 2-3), averaged over the pixels::

      p_t = p      if g = 1        FL = mean_i  -(1 - p_t)^gamma * log(p_t)
      p_t = 1 - p  if g = 0

  There is no alpha weighting: the paper has none.
- Dice loss with squared terms in the denominator (Eq. 4)::

      DL = 1 - (2 * sum_i p_i g_i + smooth) / (sum_i p_i^2 + sum_i g_i^2 + smooth)

- DiceFocalLoss (Eq. 5): ``L = lambda_dice * DL + lambda_focal * FL`` with
  ``lambda_dice = 0.8``, ``lambda_focal = 0.2``, ``gamma = 4``.

**"P is the binarized prediction".** The paper says Eq. 4 takes the binarized
prediction. A thresholded mask has zero gradient almost everywhere, so a loss
built on it cannot train the network; here ``P`` is the soft probability map
``sigmoid(logits)``. For a binary ``P`` the squares change nothing
(``p^2 = p``) and Eq. 4 is one minus the Dice score, which is probably what the
sentence describes: the evaluation metric, not the training signal. The Dice
*metric* on binarized masks is :mod:`crackess.metrics.segmentation`.

**smooth.** Eq. 4 has none, and is 0/0 when the target is empty and the
prediction underflows to zero. ``smooth=1e-5`` in numerator and denominator
(the value MONAI's DiceLoss uses) makes that case 0 and changes any other
value by less than ``1e-5 / denominator``; ``smooth=0`` is Eq. 4 exactly.

**Soft targets.** For ``g`` strictly between 0 and 1 (e.g. a resized mask) the
focal term uses ``p_t = g p + (1 - g)(1 - p)`` and the cross-entropy
``-(g log p + (1 - g) log(1 - p))``; at ``g`` in {0, 1} this is Eq. 2-3.

Numerics: ``log p`` and ``log(1 - p)`` come from ``logsigmoid(x)`` and
``logsigmoid(-x)``, and ``(1 - p_t)^gamma`` from ``exp(gamma * log(1 - p_t))``,
so neither term overflows or loses precision at large ``|x|``. The loss is
computed in float32 (or float64 for float64 input) even under autocast.

**Ignored pixels.** An optional ``weight`` of the target's shape, 1 where the
pixel counts and 0 where it is neither crack nor background (a region labelled
as an area), removes pixels from both terms: the focal mean runs over the
weighted pixels, and the Dice sums take ``w p`` and ``w g``. All-ones weights
give the unweighted loss exactly.

Reduction: each sample gets its own Dice (over all its pixels) and its own
focal mean; ``reduction`` then averages (``"mean"``), adds (``"sum"``) or
returns (``"none"``) the per-sample losses. ``batch_dice=True`` instead pools
the Dice sums over the whole batch, one Dice per batch (steadier when many
crops hold little crack); it needs ``reduction="mean"`` or ``"sum"``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import InputError

_REDUCTIONS = ("mean", "sum", "none")


def _check(logits: torch.Tensor, target: torch.Tensor, name: str = "target") -> tuple[torch.Tensor, torch.Tensor]:
    if not isinstance(logits, torch.Tensor) or not isinstance(target, torch.Tensor):
        raise InputError(
            f"logits and {name} must be tensors, got {type(logits).__name__} and {type(target).__name__}"
        )
    if not logits.is_floating_point():
        raise InputError(f"logits must be floating point, got {logits.dtype}")
    if logits.ndim < 2:
        raise InputError(f"logits must be (B, ...) with at least 2 dims, got shape {tuple(logits.shape)}")
    if target.shape != logits.shape:
        raise InputError(f"{name} shape {tuple(target.shape)} differs from logits shape {tuple(logits.shape)}")
    if logits.shape[0] == 0 or logits[0].numel() == 0:
        raise InputError(f"logits are empty, shape {tuple(logits.shape)}")
    dtype = torch.float64 if logits.dtype == torch.float64 else torch.float32
    x = logits.to(dtype)
    g = target.to(dtype)
    if not target.dtype == torch.bool:
        lo, hi = torch.aminmax(g)
        if bool(lo < 0) or bool(hi > 1):
            raise InputError(f"{name} must lie in [0, 1], got values in [{float(lo):.4g}, {float(hi):.4g}]")
    return x.flatten(1), g.flatten(1)


def _check_params(lambda_dice: float, lambda_focal: float, gamma: float, smooth: float, reduction: str,
                  batch_dice: bool) -> None:
    for name, v in (("lambda_dice", lambda_dice), ("lambda_focal", lambda_focal), ("gamma", gamma),
                    ("smooth", smooth)):
        if not (isinstance(v, (int, float)) and v >= 0 and v == v and v != float("inf")):
            raise InputError(f"{name} must be a finite number >= 0, got {v!r}")
    if reduction not in _REDUCTIONS:
        raise InputError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    if batch_dice and reduction == "none":
        raise InputError("batch_dice=True gives one Dice per batch; use reduction='mean' or 'sum'")


def _pixel_mean(v: torch.Tensor, w: torch.Tensor | None) -> torch.Tensor:
    if w is None:
        return v.mean(dim=1)
    return (v * w).sum(dim=1) / w.sum(dim=1).clamp_min(1.0)


def focal_loss_per_sample(x: torch.Tensor, g: torch.Tensor, gamma: float, w: torch.Tensor | None = None
                          ) -> torch.Tensor:
    """Eq. 2-3 averaged over pixels: ``(B, N)`` logits and targets (and optional pixel weights)
    -> ``(B,)``."""
    log_p = F.logsigmoid(x)
    log_q = F.logsigmoid(-x)  # log(1 - p)
    ce = -(g * log_p + (1 - g) * log_q)
    if gamma == 0:
        return _pixel_mean(ce, w)
    # log(1 - p_t) = log(g (1-p) + (1-g) p); at g in {0,1} one branch is log(0) = -inf,
    # which logaddexp turns into the other branch exactly (and gives it all the gradient).
    log_1m_pt = torch.logaddexp(torch.log(g) + log_q, torch.log1p(-g) + log_p)
    return _pixel_mean(torch.exp(gamma * log_1m_pt) * ce, w)


def _dice_sums(x: torch.Tensor, g: torch.Tensor, w: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
    p = torch.sigmoid(x)
    if w is not None:
        p, g = p * w, g * w
    inter = (p * g).sum(dim=1)
    denom = (p * p).sum(dim=1) + (g * g).sum(dim=1)
    return inter, denom


def dice_loss(logits: torch.Tensor, target: torch.Tensor, *, smooth: float = 1e-5,
              reduction: str = "mean", batch_dice: bool = False) -> torch.Tensor:
    """Eq. 4 on ``sigmoid(logits)``; shapes and options as :func:`dice_focal_loss`."""
    return dice_focal_loss(logits, target, lambda_dice=1.0, lambda_focal=0.0, smooth=smooth,
                           reduction=reduction, batch_dice=batch_dice)


def focal_loss(logits: torch.Tensor, target: torch.Tensor, *, gamma: float = 4.0,
               reduction: str = "mean") -> torch.Tensor:
    """Eq. 2-3, pixel mean per sample; shapes and options as :func:`dice_focal_loss`."""
    return dice_focal_loss(logits, target, lambda_dice=0.0, lambda_focal=1.0, gamma=gamma,
                           reduction=reduction)


def dice_focal_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    *,
    lambda_dice: float = 0.8,
    lambda_focal: float = 0.2,
    gamma: float = 4.0,
    smooth: float = 1e-5,
    reduction: str = "mean",
    batch_dice: bool = False,
    weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """The paper's DiceFocalLoss (Eq. 5); definitions in the module docstring.

    Args:
        logits: ``(B, ...)`` float, e.g. ``(B, 1, H, W)`` mask logits; every
            dim after the first belongs to one sample.
        target: same shape, bool or float in [0, 1] (1 = crack).
        lambda_dice, lambda_focal, gamma: Eq. 5 and Eq. 2.
        smooth: added to the Dice numerator and denominator.
        reduction: ``"mean"`` | ``"sum"`` | ``"none"`` over samples.
        batch_dice: pool the Dice sums over the batch.
        weight: None, or the target's shape with values in [0, 1]: 0 leaves a pixel out
            of both terms (ignored regions).

    Returns:
        A scalar, or ``(B,)`` for ``reduction="none"``, in float32 (float64
        for float64 logits).

    Raises:
        InputError: non-tensor input, shape mismatch, targets outside [0, 1],
            negative weights or an unknown reduction.
    """
    _check_params(lambda_dice, lambda_focal, gamma, smooth, reduction, batch_dice)
    x, g = _check(logits, target)
    w = None
    if weight is not None:
        _, w = _check(logits, weight, "weight")
    per_sample = x.new_zeros(x.shape[0])
    if lambda_focal:
        per_sample = per_sample + lambda_focal * focal_loss_per_sample(x, g, float(gamma), w)
    dice_scalar = None
    if lambda_dice:
        inter, denom = _dice_sums(x, g, w)
        if batch_dice:
            dice_scalar = 1 - (2 * inter.sum() + smooth) / (denom.sum() + smooth)
        else:
            per_sample = per_sample + lambda_dice * (1 - (2 * inter + smooth) / (denom + smooth))
    if reduction == "none":
        return per_sample
    out = per_sample.mean() if reduction == "mean" else per_sample.sum()
    if dice_scalar is not None:
        # Under "sum" the batch Dice counts once per sample, like the focal part.
        out = out + lambda_dice * dice_scalar * (1 if reduction == "mean" else x.shape[0])
    return out


class DiceFocalLoss(nn.Module):
    """Module form of :func:`dice_focal_loss`: stores the settings, delegates.

    ``DiceFocalLoss()(logits, target)`` with the paper's defaults
    (``lambda_dice=0.8, lambda_focal=0.2, gamma=4.0``).
    """

    def __init__(self, lambda_dice: float = 0.8, lambda_focal: float = 0.2, gamma: float = 4.0, *,
                 smooth: float = 1e-5, reduction: str = "mean", batch_dice: bool = False):
        super().__init__()
        _check_params(lambda_dice, lambda_focal, gamma, smooth, reduction, batch_dice)
        self.lambda_dice = float(lambda_dice)
        self.lambda_focal = float(lambda_focal)
        self.gamma = float(gamma)
        self.smooth = float(smooth)
        self.reduction = reduction
        self.batch_dice = bool(batch_dice)

    def forward(self, logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None
                ) -> torch.Tensor:
        return dice_focal_loss(logits, target, lambda_dice=self.lambda_dice, lambda_focal=self.lambda_focal,
                               gamma=self.gamma, smooth=self.smooth, reduction=self.reduction,
                               batch_dice=self.batch_dice, weight=weight)

    def extra_repr(self) -> str:
        return (f"lambda_dice={self.lambda_dice}, lambda_focal={self.lambda_focal}, gamma={self.gamma}, "
                f"smooth={self.smooth}, reduction={self.reduction!r}, batch_dice={self.batch_dice}")


__all__ = ["DiceFocalLoss", "dice_focal_loss", "dice_loss", "focal_loss", "focal_loss_per_sample"]
