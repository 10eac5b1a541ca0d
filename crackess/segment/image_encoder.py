"""EdgeSAM's image encoder: RepViT-M1, two-scale fusion and the SAM neck.

Input ``(B, 3, 1024, 1024)`` normalised and zero-padded image, output
``(B, 256, 64, 64)`` image embeddings. Module and parameter names follow the
released (unfused) checkpoint exactly, e.g.
``features.9.token_mixer.1.fc1.weight`` or ``features.9.channel_mixer.m.0.c.weight``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from ..layers.common import GELU, Conv2dBN, LayerNorm2d


def _make_divisible(v: float, divisor: int = 8) -> int:
    # Nearest multiple of `divisor`, never below it (timm's rounding with limit 0).
    return max(divisor, int(v + divisor / 2) // divisor * divisor)


class SqueezeExcite(nn.Module):
    """Channel attention: pool -> 1x1 conv (fc1) -> ReLU -> 1x1 conv (fc2) -> sigmoid gate."""

    def __init__(self, channels: int, rd_ratio: float = 0.25):
        super().__init__()
        rd = _make_divisible(channels * rd_ratio)
        self.fc1 = nn.Conv2d(channels, rd, 1, bias=True)
        self.fc2 = nn.Conv2d(rd, channels, 1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = x.mean((2, 3), keepdim=True)
        s = self.fc2(F.relu(self.fc1(s)))
        return x * torch.sigmoid(s)


class RepVGGDW(nn.Module):
    """Depthwise 3x3 branch + depthwise 1x1 branch + identity.

    :meth:`fuse` merges the three into one depthwise 3x3 conv with bias
    (valid in eval mode only).
    """

    def __init__(self, channels: int):
        super().__init__()
        self.conv = Conv2dBN(channels, channels, 3, 1, 1, groups=channels)
        self.conv1 = Conv2dBN(channels, channels, 1, 1, 0, groups=channels)
        self.fused_conv: nn.Conv2d | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fused_conv is not None:
            return self.fused_conv(x)
        return self.conv(x) + self.conv1(x) + x

    @torch.no_grad()
    def fuse(self) -> None:
        c3 = self.conv.fused()
        c1 = self.conv1.fused()
        w = c3.weight.clone()
        w[:, :, 1:2, 1:2] += c1.weight
        w[:, :, 1, 1] += 1.0  # identity as a depthwise centre tap
        c3.weight.copy_(w)
        assert c3.bias is not None and c1.bias is not None   # fused() always returns a conv with bias
        c3.bias.add_(c1.bias)
        self.fused_conv = c3
        del self.conv, self.conv1


class Residual(nn.Module):
    def __init__(self, m: nn.Module):
        super().__init__()
        self.m = m

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.m(x)


class RepViTBlock(nn.Module):
    """One RepViT block: ``channel_mixer(token_mixer(x))``.

    Stride 1: token mixer = [RepVGGDW, SE or Identity].
    Stride 2: token mixer = [depthwise 3x3 s2 Conv2dBN, SE or Identity, 1x1 Conv2dBN].
    The channel mixer is a residual 1x1 -> GELU -> 1x1 FFN with hidden width 2x.
    """

    def __init__(self, in_ch: int, out_ch: int, stride: int, use_se: bool):
        super().__init__()
        se = SqueezeExcite(in_ch) if use_se else nn.Identity()
        if stride == 2:
            self.token_mixer = nn.Sequential(
                Conv2dBN(in_ch, in_ch, 3, 2, 1, groups=in_ch), se, Conv2dBN(in_ch, out_ch, 1)
            )
        else:
            if in_ch != out_ch:
                raise ValueError("a stride-1 RepViT block keeps its width")
            self.token_mixer = nn.Sequential(RepVGGDW(in_ch), se)
        hidden = 2 * out_ch
        self.channel_mixer = Residual(nn.Sequential(Conv2dBN(out_ch, hidden), GELU(), Conv2dBN(hidden, out_ch)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.channel_mixer(self.token_mixer(x))


@dataclass(frozen=True)
class RepViTConfig:
    """Architecture of the encoder backbone.

    ``stages`` lists ``(channels, num_blocks)``; the first block of every
    stage after the first downsamples by 2. ``se_blocks`` are the indices in
    ``features`` (1-based after the stem) that carry an SE module.
    """

    stem_channels: tuple[int, int] = (24, 48)
    stages: tuple[tuple[int, int], ...] = ((48, 3), (96, 4), (192, 16), (384, 3))
    se_blocks: frozenset = field(default_factory=lambda: frozenset({1, 5, 9, 11, 13, 15, 17, 19, 21, 25}))
    embed_dim: int = 256
    upsample_mode: str = "bicubic"


class RepViTImageEncoder(nn.Module):
    """RepViT-M1 backbone with EdgeSAM's stage-2/3 fusion and the SAM neck.

    Args:
        config: the architecture; the default is the released EdgeSAM model.
        upsample_mode: ``"bicubic"`` (the official PyTorch predictor) or
            ``"bilinear"`` (the official ONNX/CoreML exports). They give
            different embeddings with the same weights.

    Shapes: ``(B, 3, 1024, 1024) -> (B, 256, 64, 64)``. Any input whose sides
    are multiples of 32 works; the output is 1/16 of the input.
    """

    def __init__(self, config: RepViTConfig | None = None, upsample_mode: str | None = None):
        super().__init__()
        cfg = config or RepViTConfig()
        mode = upsample_mode or cfg.upsample_mode
        if mode not in ("bicubic", "bilinear"):
            raise ValueError(f"upsample_mode must be 'bicubic' or 'bilinear', got {mode!r}")
        self.config = cfg
        s0, s1 = cfg.stem_channels
        layers: list[nn.Module] = [nn.Sequential(Conv2dBN(3, s0, 3, 2, 1), GELU(), Conv2dBN(s0, s1, 3, 2, 1))]
        in_ch = s1
        self.stage_ends: list[int] = []
        for si, (ch, n) in enumerate(cfg.stages):
            for bi in range(n):
                stride = 2 if (si > 0 and bi == 0) else 1
                idx = len(layers)
                layers.append(RepViTBlock(in_ch, ch, stride, idx in cfg.se_blocks))
                in_ch = ch
            self.stage_ends.append(len(layers) - 1)
        self.features = nn.ModuleList(layers)
        c2, c3 = cfg.stages[2][0], cfg.stages[3][0]
        d = cfg.embed_dim
        self.fuse_stage2 = nn.Conv2d(c2, d, 1, bias=False)
        self.fuse_stage3 = _FuseUp(c3, d, mode)
        self.neck = nn.Sequential(
            nn.Conv2d(d, d, 1, bias=False), LayerNorm2d(d), nn.Conv2d(d, d, 3, padding=1, bias=False), LayerNorm2d(d)
        )

    def lora_target_names(self, targets: tuple[str, ...] = ("se", "channel_mixer")) -> list[str]:
        """Names (relative to this encoder) of the convs the paper adapts with ConvLoRA.

        ``"se"``: both 1x1 convs of every SE module (``token_mixer.1.fc1/fc2``);
        ``"channel_mixer"``: both 1x1 convs of every RepViT channel mixer
        (``channel_mixer.m.0.c`` / ``m.2.c``). Patch embedding, token-mixer
        convs, fusion convs and the neck are never targets.
        """
        names = []
        for i, block in enumerate(self.features):
            if not isinstance(block, RepViTBlock):
                continue
            if "se" in targets:
                for j, m in enumerate(block.token_mixer):
                    if isinstance(m, SqueezeExcite):
                        names += [f"features.{i}.token_mixer.{j}.fc1", f"features.{i}.token_mixer.{j}.fc2"]
            if "channel_mixer" in targets:
                names += [f"features.{i}.channel_mixer.m.0.c", f"features.{i}.channel_mixer.m.2.c"]
        return names

    @property
    def upsample_mode(self) -> str:
        return self.fuse_stage3.mode

    @upsample_mode.setter
    def upsample_mode(self, mode: str) -> None:
        if mode not in ("bicubic", "bilinear"):
            raise ValueError(f"upsample_mode must be 'bicubic' or 'bilinear', got {mode!r}")
        self.fuse_stage3.set_mode(mode)

    def forward_stages(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The four stage outputs (strides 4, 8, 16, 32)."""
        outs = []
        for i, f in enumerate(self.features):
            x = f(x)
            if i in self.stage_ends:
                outs.append(x)
        return outs

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_with_early(x)[0]

    def forward_with_early(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The embedding ``(B, 256, S/16, S/16)`` and the first stage's features ``(B, 48, S/4, S/4)``
        from one pass (the high-resolution mask head reads the latter)."""
        stages = self.forward_stages(x)
        x = self.fuse_stage2(stages[2]) + self.fuse_stage3(stages[3])
        return self.neck(x), stages[0]

    @torch.no_grad()
    def fuse(self) -> "RepViTImageEncoder":
        """Fold every conv+BN pair and merge the RepVGG branches (eval only).

        Changes the state-dict keys; load checkpoints before fusing. Refuses
        when ConvLoRA adapters are still unmerged.
        """
        for name, m in self.named_modules():
            if type(m).__name__ == "ConvLoRA" and not getattr(m, "merged", False):
                raise RuntimeError(f"merge ConvLoRA adapters before fusing ({name})")
        for m in list(self.modules()):
            if isinstance(m, RepVGGDW) and m.fused_conv is None:
                m.fuse()
        _replace_conv_bn(self)
        return self


class _FuseUp(nn.Module):
    """1x1 conv then 2x upsampling (``op_list`` matches the checkpoint keys)."""

    def __init__(self, in_ch: int, out_ch: int, mode: str):
        super().__init__()
        self.mode = mode
        self.op_list = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, bias=False), nn.Upsample(scale_factor=2, mode=mode))

    def set_mode(self, mode: str) -> None:
        self.mode = mode
        self.op_list[1] = nn.Upsample(scale_factor=2, mode=mode)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.op_list(x)


def _replace_conv_bn(module: nn.Module) -> None:
    for name, child in list(module.named_children()):
        if isinstance(child, Conv2dBN):
            # A merged ConvLoRA `c` already holds W0 + delta, so folding its weight is exact.
            setattr(module, name, child.fused())
        else:
            _replace_conv_bn(child)


__all__ = ["RepViTImageEncoder", "RepViTConfig", "RepViTBlock", "RepVGGDW", "SqueezeExcite"]
