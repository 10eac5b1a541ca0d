"""The networks of the published crack segmenters that crackess is timed against, written for timing.

``UNetVGG16``: a U-Net whose encoder is VGG16's 13 convolutions (with ReLU, max-pooled between
its five stages) and whose decoder doubles the size per scale with a 3x3 conv and a transposed
conv, fed the encoder stage of the same scale: the layout of the VGG16 U-Net that crack
segmentation work commonly trains, and of the UNet-VGG16 baseline that the NHA12D survey
reports (the best published model on those frames). Random weights: only its cost is
measured, never its masks.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

VGG16_STAGES = ((64, 64), (128, 128), (256, 256, 256), (512, 512, 512), (512, 512, 512))


def _conv(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(inplace=True))


class _Up(nn.Module):
    """3x3 conv to ``mid`` channels, then a stride-2 transposed conv to ``out`` (twice the size)."""

    def __init__(self, c_in: int, mid: int, out: int):
        super().__init__()
        self.conv = _conv(c_in, mid)
        self.up = nn.ConvTranspose2d(mid, out, 4, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.up(self.conv(x)))


class UNetVGG16(nn.Module):
    """``(B, 3, H, W)`` -> ``(B, 1, H, W)`` crack logits; ``H`` and ``W`` multiples of 32.

    The decoder of the common VGG16 U-Net for cracks (``f`` base filters, 32 by default): a centre
    block on the pooled last stage, then per scale a 3x3 conv and a transposed conv that doubles the
    size, each fed the upsampled features concatenated with the encoder stage of that scale, and a
    last 3x3 conv at full resolution before the 1x1 logit.
    """

    def __init__(self, f: int = 32):
        super().__init__()
        stages, c = [], 3
        for widths in VGG16_STAGES:
            layers = []
            for w in widths:
                layers.append(_conv(c, w))
                c = w
            stages.append(nn.Sequential(*layers))
        self.encoder = nn.ModuleList(stages)
        self.centre = _Up(512, 16 * f, 8 * f)
        self.decoder = nn.ModuleList([
            _Up(512 + 8 * f, 16 * f, 8 * f),            # 1/16 -> 1/8
            _Up(512 + 8 * f, 16 * f, 8 * f),            # 1/8 -> 1/4
            _Up(256 + 8 * f, 8 * f, 2 * f),             # 1/4 -> 1/2
            _Up(128 + 2 * f, 4 * f, f),                 # 1/2 -> 1
        ])
        self.last = _conv(64 + f, f)
        self.out = nn.Conv2d(f, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = []
        for i, stage in enumerate(self.encoder):
            x = stage(x if i == 0 else F.max_pool2d(x, 2))
            feats.append(x)
        x = self.centre(F.max_pool2d(x, 2))
        for skip, block in zip(reversed(feats[1:]), self.decoder):
            x = block(torch.cat([x, skip], 1))
        return self.out(self.last(torch.cat([x, feats[0]], 1)))


def unet_vgg16_runner(hw: tuple[int, int], precision: str = "fp32", device: torch.device | str = "cpu"):
    """A callable that segments one ``hw`` frame with a random-weight UNet-VGG16 on ``device``:
    channels-last, no gradients, weights stored in ``precision`` (the fairest CPU setting for the
    peer, and cuDNN's preferred layout for its tensor cores)."""
    torch.manual_seed(0)
    h, w = (-(-hw[0] // 32) * 32, -(-hw[1] // 32) * 32)        # padded to the network's stride
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    # torch before 2.16 types Module.to without memory_format (the ignore is unused on 2.16)
    net = UNetVGG16().eval().to(device=device, dtype=dtype).to(memory_format=torch.channels_last)  # type: ignore[call-overload, unused-ignore]
    x = torch.rand(1, 3, h, w).to(device=device, dtype=dtype).contiguous(memory_format=torch.channels_last)

    def run() -> torch.Tensor:
        with torch.inference_mode():
            return net(x)

    return run


__all__ = ["UNetVGG16", "unet_vgg16_runner", "VGG16_STAGES"]
