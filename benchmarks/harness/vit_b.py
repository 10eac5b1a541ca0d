"""A SAM ViT-B image encoder for timing only (random weights).

The architecture CrackSAM fine-tunes: 16 x 16 patches of a 1024 image (a
64 x 64 grid), 12 transformer blocks of width 768 with 12 heads, windowed
attention (14 x 14 windows) except global attention in blocks 2, 5, 8 and
11, decomposed relative position terms, a 3072-wide MLP, and a conv neck to
256 channels. Written from the SAM paper's description; the
``segment-anything`` package's encoder is used instead when it is installed
(``--sam-package``), so the two can be checked against each other.
"""

from __future__ import annotations

from functools import partial

import torch
import torch.nn.functional as F
from torch import nn

from crackess.layers.common import LayerNorm2d


class _Attention(nn.Module):
    rel_index: torch.Tensor

    def __init__(self, dim: int, heads: int, size: int):
        super().__init__()
        self.heads, self.scale = heads, (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)
        hd = dim // heads
        self.rel_h = nn.Parameter(torch.zeros(2 * size - 1, hd))
        self.rel_w = nn.Parameter(torch.zeros(2 * size - 1, hd))
        idx = torch.arange(size)
        self.register_buffer("rel_index", (idx[:, None] - idx[None, :] + size - 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, h, w, c = x.shape
        qkv = self.qkv(x).reshape(b, h * w, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.reshape(3, b * self.heads, h * w, -1).unbind(0)
        attn = (q * self.scale) @ k.transpose(-2, -1)
        rq = q.reshape(b * self.heads, h, w, -1)
        rh = torch.einsum("bhwc,hkc->bhwk", rq, self.rel_h[self.rel_index[:h, :h]])
        rw = torch.einsum("bhwc,wkc->bhwk", rq, self.rel_w[self.rel_index[:w, :w]])
        attn = attn.view(-1, h, w, h, w) + rh[..., :, None] + rw[..., None, :]
        attn = attn.view(-1, h * w, h * w).softmax(-1)
        out = (attn @ v).view(b, self.heads, h, w, -1).permute(0, 2, 3, 1, 4).reshape(b, h, w, c)
        return self.proj(out)


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int, window: int, grid: int):
        super().__init__()
        self.window = window
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = _Attention(dim, heads, window if window else grid)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.norm1(x)
        if self.window:
            b, h, w, c = y.shape
            s = self.window
            ph, pw = (-h) % s, (-w) % s
            y = F.pad(y, (0, 0, 0, pw, 0, ph))
            hp, wp = h + ph, w + pw
            y = y.view(b, hp // s, s, wp // s, s, c).permute(0, 1, 3, 2, 4, 5).reshape(-1, s, s, c)
            y = self.attn(y)
            y = y.view(b, hp // s, wp // s, s, s, c).permute(0, 1, 3, 2, 4, 5).reshape(b, hp, wp, c)[:, :h, :w]
        else:
            y = self.attn(y)
        x = x + y
        return x + self.mlp(self.norm2(x))


class SamViTB(nn.Module):
    """``(B, 3, 1024, 1024)`` -> ``(B, 256, 64, 64)`` image embeddings, SAM ViT-B shaped."""

    def __init__(self, img_size: int = 1024, dim: int = 768, depth: int = 12, heads: int = 12, window: int = 14,
                 global_blocks: tuple[int, ...] = (2, 5, 8, 11)):
        super().__init__()
        grid = img_size // 16
        self.patch = nn.Conv2d(3, dim, 16, 16)
        self.pos = nn.Parameter(torch.zeros(1, grid, grid, dim))
        self.blocks = nn.ModuleList([_Block(dim, heads, 0 if i in global_blocks else window, grid)
                                     for i in range(depth)])
        self.neck = nn.Sequential(nn.Conv2d(dim, 256, 1, bias=False), LayerNorm2d(256),
                                  nn.Conv2d(256, 256, 3, padding=1, bias=False), LayerNorm2d(256))
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.normal_(p, std=0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.patch(x).permute(0, 2, 3, 1) + self.pos
        for blk in self.blocks:
            x = blk(x)
        return self.neck(x.permute(0, 3, 1, 2))


def sam_package_encoder():
    """The ``segment-anything`` package's ViT-B encoder with random weights, or ``None`` if absent."""
    try:
        from segment_anything.modeling.image_encoder import (
            ImageEncoderViT,  # optional: the official package, when installed
        )
    except Exception:  # noqa: BLE001 - optional; it also fails without torchvision
        return None

    return ImageEncoderViT(depth=12, embed_dim=768, img_size=1024, mlp_ratio=4,
                           norm_layer=partial(torch.nn.LayerNorm, eps=1e-6), num_heads=12, patch_size=16,
                           qkv_bias=True, use_rel_pos=True, global_attn_indexes=(2, 5, 8, 11), window_size=14,
                           out_chans=256)


__all__ = ["SamViTB", "sam_package_encoder"]
