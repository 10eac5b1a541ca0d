"""Test-only export wrapper of the detector's post-processing."""

from __future__ import annotations

import torch
from torch import nn

from crackess.detect.postprocess import YOLOv8Postprocess


class PostprocessExport(nn.Module):
    """Tuple-returning wrapper of :class:`YOLOv8Postprocess` for ``torch.onnx.export``.

    Outputs, in order, :data:`ONNX_OUTPUT_NAMES`.
    """

    def __init__(self, post: YOLOv8Postprocess):
        super().__init__()
        self.post = post

    def forward(self, raw: torch.Tensor):
        return self.post.tensors(raw)
