"""Test-only wrappers and references for CMRM: the point extraction as an exportable module, and
the sampling-grid paste that :func:`crackess.refine.crops.paste_crops_max` must equal."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from crackess.export.pipeline_graph import EXPORT_CC_MAX_ROUNDS, EXPORT_CC_ROUNDS
from crackess.refine.crops import crop_scale
from crackess.refine.engines import extract_prompts
from crackess.refine.rounds import unrolled_cc_rounds

CMRM_IO = (["m", "m2", "kernel_index"], ["points", "point_labels", "refine"])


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


def paste_from_crops(crop_maps: torch.Tensor, rois: torch.Tensor, size: int, image_hw: tuple[int, int],
                     out_hw: tuple[int, int] | None = None) -> torch.Tensor:
    """Inverse of :func:`sample_into_crops` for ``(K, 1, L, L)`` crop logits ->
    ``(K, 1, H', W')`` logits in the original frame (``-inf``-like outside each ROI)."""
    h, w = image_hw
    oh, ow = out_hw or image_hw
    k, _, low, _ = crop_maps.shape
    s = crop_scale(rois, size)
    ys = (torch.arange(oh, device=rois.device).float() + 0.5) * (h / oh)
    xs = (torch.arange(ow, device=rois.device).float() + 0.5) * (w / ow)
    # original -> crop model frame -> crop low-res normalised coords
    mx = (xs[None] - rois[:, 0:1]) * s[:, None]
    my = (ys[None] - rois[:, 1:2]) * s[:, None]
    gx = 2 * mx / size - 1
    gy = 2 * my / size - 1
    grid = torch.stack([gx[:, None, :].expand(k, oh, ow), gy[:, :, None].expand(k, oh, ow)], dim=-1)
    inside = ((xs[None] >= rois[:, 0:1]) & (xs[None] < rois[:, 2:3]))[:, None, :] & \
             ((ys[None] >= rois[:, 1:2]) & (ys[None] < rois[:, 3:4]))[:, :, None]
    vals = F.grid_sample(crop_maps, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return torch.where(inside[:, None], vals, torch.tensor(-20.0, device=rois.device))
