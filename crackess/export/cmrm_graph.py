"""Export wrapper for the tensor CMRM point extraction."""

from __future__ import annotations

import torch
from torch import nn

from ..refine.engines import extract_prompts
from ..refine.rounds import unrolled_cc_rounds

CMRM_IO = (["m", "m2", "kernel_index"], ["points", "point_labels", "refine"])
# Rounds of connected-component propagation in exported graphs. Real crack masks at 256 x 256
# need at most about 11, most 0-4 (docs/cmrm.md). A graph with unrolled rounds pays for all 24 on every
# frame; one with an ONNX Loop stops as soon as a round changes nothing, so its cap can be higher.
EXPORT_CC_ROUNDS = 24
EXPORT_CC_MAX_ROUNDS = 64


class CMRMPointsGraph(nn.Module):
    """``m, m2 (B, 1, H, W)`` float (> 0.5 = crack), ``kernel_index (B,)`` int64 ->
    ``points (B, P, 2)``, ``point_labels (B, P)`` float, ``refine (B,)`` float.
    Deterministic mode; connected components run at most ``cc_rounds`` rounds, in one ONNX
    ``Loop`` that stops when a round changes nothing, or as ``cc_rounds`` unrolled rounds
    (``unrolled=True``, for runtimes without ``Loop``)."""

    def __init__(self, points: int = 4, capacity: int = 32, cc_rounds: int | None = None,
                 unrolled: bool = False):
        super().__init__()
        if cc_rounds is None:
            cc_rounds = EXPORT_CC_ROUNDS if unrolled else EXPORT_CC_MAX_ROUNDS
        self.points, self.capacity, self.cc_rounds, self.unrolled = points, capacity, int(cc_rounds), bool(unrolled)

    def forward(self, m: torch.Tensor, m2: torch.Tensor, kernel_index: torch.Tensor):
        with unrolled_cc_rounds(self.unrolled):
            out = extract_prompts(m > 0.5, m2 > 0.5, kernel_index, self.points, capacity=self.capacity,
                                  deterministic=True, cc_iterations=self.cc_rounds)
        return out.points, out.labels.float(), out.refine.float()


__all__ = ["CMRMPointsGraph", "CMRM_IO", "EXPORT_CC_ROUNDS", "EXPORT_CC_MAX_ROUNDS"]
