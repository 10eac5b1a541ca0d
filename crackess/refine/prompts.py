"""What CMRM's point extraction takes and gives, whichever engine runs it."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import InputError

POINTS_PER_SET = {2: 1, 4: 2, 6: 3}


@dataclass
class CMRMPrompts:
    """Point prompts CMRM derives for a batch of crops (mask-pixel frame).

    ``points (B, 2k, 2)`` as ``(x, y)``, negatives first; ``labels (B, 2k)``:
    0 negative (from ``M & ~M'``), 1 positive (from ``M & M'``), -1 padding;
    ``refine (B,)``: any point found (else the initial mask is kept);
    ``diff``, ``inter``: the eroded maps ``(B, H, W)``; ``soft_points``: the
    differentiable coordinates in soft mode; ``overflow (B, 2)``: components of the
    difference / intersection map beyond the tensor engine's capacity (0 for OpenCV).
    """

    points: torch.Tensor
    labels: torch.Tensor
    refine: torch.Tensor
    diff: torch.Tensor
    inter: torch.Tensor
    soft_points: torch.Tensor | None = None
    overflow: torch.Tensor | None = None


def check_cmrm_points(points) -> int:
    """``points`` if it is a CMRM variant (2, 4 or 6 prompts per crop), else a typed error."""
    if isinstance(points, bool) or points not in POINTS_PER_SET:
        raise InputError(f"points must be 2, 4 or 6, got {points!r}")
    return int(points)


def check_prompt_inputs(m: torch.Tensor, m2: torch.Tensor, points: int) -> int:
    """The checks every engine makes on ``M``, ``M'`` and the variant; returns points per map (1, 2 or 3)."""
    check_cmrm_points(points)
    if not (isinstance(m, torch.Tensor) and isinstance(m2, torch.Tensor)):
        raise InputError(f"M and M' must be tensors, got {type(m).__name__} and {type(m2).__name__}")
    if m.dim() != 4 or m.shape[1] != 1 or m.shape != m2.shape:
        raise InputError(f"M and M' must both be (B, 1, H, W), got {tuple(m.shape)} and {tuple(m2.shape)}")
    return POINTS_PER_SET[points]


__all__ = ["POINTS_PER_SET", "CMRMPrompts", "check_cmrm_points", "check_prompt_inputs"]
