"""Export wrapper for the tensor CMRM point extraction."""

from __future__ import annotations

import torch
from torch import nn

from ..refine.cmrm import extract_prompts

CMRM_IO = (["m", "m2", "kernel_index"], ["points", "point_labels", "refine"])
# Rounds of connected-component propagation in exported graphs. Real crack
# masks at 256 x 256 need about 10 (docs/cmrm.md); the margin costs little.
EXPORT_CC_ROUNDS = 24


class CMRMPointsGraph(nn.Module):
    """``m, m2 (B, 1, H, W)`` float (> 0.5 = crack), ``kernel_index (B,)`` int64 ->
    ``points (B, P, 2)``, ``point_labels (B, P)`` float, ``refine (B,)`` float.
    Deterministic mode, fixed connected-component rounds."""

    def __init__(self, points: int = 4, capacity: int = 32, cc_rounds: int = EXPORT_CC_ROUNDS):
        super().__init__()
        self.points, self.capacity, self.cc_rounds = points, capacity, cc_rounds

    def forward(self, m: torch.Tensor, m2: torch.Tensor, kernel_index: torch.Tensor):
        out = extract_prompts(m > 0.5, m2 > 0.5, kernel_index, self.points, capacity=self.capacity,
                              deterministic=True, cc_iterations=self.cc_rounds)
        return out.points, out.labels.float(), out.refine.float()


__all__ = ["CMRMPointsGraph", "CMRM_IO", "EXPORT_CC_ROUNDS"]
