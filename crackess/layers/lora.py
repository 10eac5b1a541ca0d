"""ConvLoRA: low-rank updates of convolution weights (CrackESS Eq. 1).

For a frozen convolution ``W0`` the layer computes
``h = W0 * x + s * W_Y (W_X * x)`` where ``W_X`` is a ``rank x C_in x k x k``
convolution (same stride and padding as ``W0``; Gaussian init), ``W_Y`` a
``C_out x rank`` 1x1 convolution (zero init, so training starts from the
base model exactly) and ``s = alpha / rank``.

:class:`ConvLoRA` *is* an ``nn.Conv2d``: the frozen base weight stays at
``<name>.weight`` / ``<name>.bias``, so official checkpoints keep loading
under their own key names; the adapters add ``<name>.lora_A`` and
``<name>.lora_B``.

Grouped and depthwise convolutions are refused. A low-rank factor that
mixes channels across groups would change what a grouped conv can express
and cannot be merged back into its weight; none of the paper's targets (SE
and channel-mixer 1x1 convs, all ``groups=1``) is grouped.
"""

from __future__ import annotations

import math
import os
from typing import Any, Iterable

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import CheckpointError, CheckpointMismatchError, InputError
from .common import conv_with
from ..checkpoints import atomic_save, make_checkpoint, read_checkpoint

LORA_TARGETS = ("se", "channel_mixer")


class ConvLoRA(nn.Conv2d):
    """A frozen ``Conv2d`` plus a trainable rank-``r`` update. Build with :meth:`from_conv`."""

    def __init__(self, *args, rank: int = 8, alpha: float | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self._init_lora(rank, alpha)

    def _init_lora(self, rank: int, alpha: float | None) -> None:
        if self.groups != 1:
            raise InputError(f"ConvLoRA refuses grouped/depthwise convs (groups={self.groups}); see module docs")
        if not isinstance(rank, int) or rank < 1:
            raise InputError(f"ConvLoRA rank must be a positive int, got {rank!r}")
        kh, kw = self.kernel_size
        self.rank = rank
        self.alpha = float(alpha if alpha is not None else rank)
        self.scaling = self.alpha / rank
        self.lora_A = nn.Parameter(torch.empty(rank, self.in_channels, kh, kw, device=self.weight.device))
        self.lora_B = nn.Parameter(torch.zeros(self.out_channels, rank, 1, 1, device=self.weight.device))
        nn.init.normal_(self.lora_A, std=1.0 / math.sqrt(self.in_channels * kh * kw))
        self.merged = False
        self.weight.requires_grad_(False)
        if self.bias is not None:
            self.bias.requires_grad_(False)

    @classmethod
    def from_conv(cls, conv: nn.Conv2d, rank: int = 8, alpha: float | None = None) -> "ConvLoRA":
        """Wrap an existing conv, sharing (not copying) its weight and bias tensors."""
        if type(conv) is not nn.Conv2d:
            raise InputError(f"ConvLoRA wraps plain nn.Conv2d layers, got {type(conv).__name__}")
        if conv.groups != 1:
            raise InputError(f"ConvLoRA refuses grouped/depthwise convs (groups={conv.groups}); see module docs")
        new = cls.__new__(cls)
        nn.Module.__init__(new)
        new.__dict__.update({k: v for k, v in conv.__dict__.items()
                             if k not in ("_parameters", "_buffers", "_modules")})
        new._parameters = dict(conv._parameters)
        new._buffers = dict(conv._buffers)
        new._modules = dict(conv._modules)
        new._init_lora(rank, alpha)
        return new

    def delta_weight(self) -> torch.Tensor:
        """``s * W_Y @ W_X`` shaped like ``weight``."""
        a = self.lora_A.reshape(self.rank, -1)
        b = self.lora_B.reshape(self.out_channels, self.rank)
        return (self.scaling * (b @ a)).reshape(self.weight.shape)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = super().forward(x)
        if self.merged:
            return out
        z = F.conv2d(x, self.lora_A, None, self.stride, self.padding, self.dilation)
        return out + self.scaling * F.conv2d(z, self.lora_B)

    @torch.no_grad()
    def merge(self) -> None:
        """Fold the update into ``weight``: inference then costs exactly the base conv."""
        if self.merged:
            return
        merged = self.weight + self.delta_weight()
        if not torch.isfinite(merged).all():
            raise FloatingPointError("ConvLoRA merge produced NaN/Inf; the adapters are not finite")
        self.weight.copy_(merged)
        self.merged = True

    @torch.no_grad()
    def unmerge(self) -> None:
        """Undo :meth:`merge` (subtracts the same update again)."""
        if not self.merged:
            return
        self.weight.sub_(self.delta_weight())
        self.merged = False

    def to_conv(self) -> nn.Conv2d:
        """A plain ``nn.Conv2d`` with the merged weight (merges first)."""
        self.merge()
        return conv_with(self, self.weight, self.bias)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", rank={self.rank}, alpha={self.alpha:g}, merged={self.merged}"


# ------------------------------------------------------------------ encoder targeting
def lora_target_names(image_encoder: nn.Module, targets: Iterable[str] = LORA_TARGETS) -> list[str]:
    """Names (relative to ``image_encoder``) of the convs the paper adapts.

    The encoder names its own targets (``RepViTImageEncoder.lora_target_names``), so this
    layer needs no import of the encoder's module: ``"se"`` are the SE modules' 1x1 convs,
    ``"channel_mixer"`` the channel mixers' 1x1 convs.
    """
    targets = tuple(targets)
    unknown = set(targets) - set(LORA_TARGETS)
    if unknown:
        raise InputError(f"unknown ConvLoRA targets {sorted(unknown)}; choose from {LORA_TARGETS}")
    namer = getattr(image_encoder, "lora_target_names", None)
    if not callable(namer):
        raise InputError("inject_conv_lora expects EdgeSAM's image encoder (it names its adapter targets), "
                         f"got {type(image_encoder).__name__}")
    return namer(targets)


def inject_conv_lora(image_encoder: nn.Module, rank: int = 8, alpha: float | None = None,
                     targets: Iterable[str] = LORA_TARGETS, train_bn: bool = False) -> list[str]:
    """Wrap the paper's target convs in :class:`ConvLoRA` and freeze everything else.

    After the call only ``lora_A`` / ``lora_B`` (and, with ``train_bn``, the
    BatchNorm weights and biases) require gradients. Base weights keep their
    checkpoint names. Returns the wrapped module names (72 for EdgeSAM:
    20 SE convs + 52 channel-mixer convs).
    """
    names = lora_target_names(image_encoder, targets)
    if any(isinstance(m, ConvLoRA) for m in image_encoder.modules()):
        raise InputError("the encoder already has ConvLoRA adapters")
    for p in image_encoder.parameters():
        p.requires_grad_(False)
    for name in names:
        parent_name, attr = name.rsplit(".", 1)
        parent = image_encoder.get_submodule(parent_name)
        setattr(parent, attr, ConvLoRA.from_conv(getattr(parent, attr), rank=rank, alpha=alpha))
    if train_bn:
        for m in image_encoder.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.weight.requires_grad_(True)
                m.bias.requires_grad_(True)
    setattr(image_encoder, "_lora_config",
            {"rank": rank, "alpha": alpha, "targets": list(targets), "train_bn": train_bn})
    return names


def lora_config(module: nn.Module) -> dict[str, Any] | None:
    """The ``inject_conv_lora`` settings an encoder carries (``None`` when it has no adapters)."""
    cfg = getattr(module, "_lora_config", None)
    return dict(cfg) if isinstance(cfg, dict) else None


def lora_layers(module: nn.Module) -> list[tuple[str, ConvLoRA]]:
    return [(n, m) for n, m in module.named_modules() if isinstance(m, ConvLoRA)]


def merge_conv_lora(module: nn.Module, strip: bool = False) -> int:
    """Merge every ConvLoRA under ``module``; returns how many.

    With ``strip=True`` the wrappers are replaced by plain ``nn.Conv2d``
    layers holding the merged weights, which gives exactly the official
    EdgeSAM key layout (the adapters can then no longer be unmerged).
    """
    layers = lora_layers(module)
    for name, layer in layers:
        layer.merge()
        if strip:
            parent_name, _, attr = name.rpartition(".")
            parent = module.get_submodule(parent_name) if parent_name else module
            setattr(parent, attr, layer.to_conv())
    if strip and hasattr(module, "_lora_config"):
        del module._lora_config
    return len(layers)


def unmerge_conv_lora(module: nn.Module) -> int:
    layers = lora_layers(module)
    for _, layer in layers:
        layer.unmerge()
    return len(layers)


def lora_parameter_count(module: nn.Module) -> int:
    return sum(m.lora_A.numel() + m.lora_B.numel() for _, m in lora_layers(module))


def trainable_parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


# ------------------------------------------------------------------ adapter files
def adapter_state_dict(image_encoder: nn.Module) -> dict[str, torch.Tensor]:
    """Only what training changed: the adapters, and BN affine when trained."""
    cfg = getattr(image_encoder, "_lora_config", None)
    if cfg is None:
        raise InputError("this encoder has no ConvLoRA adapters")
    if any(m.merged for _, m in lora_layers(image_encoder)):
        raise InputError("adapters are merged; unmerge before saving adapter-only weights")
    out = {}
    for name, t in image_encoder.state_dict().items():
        leaf = name.rsplit(".", 1)[-1]
        if leaf in ("lora_A", "lora_B"):
            out[name] = t
        elif cfg.get("train_bn") and _is_bn_affine(image_encoder, name):
            out[name] = t
    return out


def _is_bn_affine(root: nn.Module, name: str) -> bool:
    mod_name, leaf = name.rsplit(".", 1)
    return leaf in ("weight", "bias") and isinstance(root.get_submodule(mod_name), nn.BatchNorm2d)


def save_lora_adapters(image_encoder: nn.Module, path: str | os.PathLike, meta: dict | None = None) -> None:
    """Write an adapter-only checkpoint (about 1 MB at rank 8)."""
    cfg = lora_config(image_encoder)
    sd = adapter_state_dict(image_encoder)
    atomic_save(make_checkpoint("edgesam-lora", sd, {"lora": cfg}, meta), path)


def load_lora_adapters(image_encoder: nn.Module, path: str | os.PathLike) -> list[str]:
    """Inject adapters as saved (rank, targets) and load their weights strictly."""
    obj = read_checkpoint(path)
    if not (isinstance(obj, dict) and obj.get("format") == "crackess" and obj.get("arch") == "edgesam-lora"):
        raise CheckpointError(f"{os.fspath(path)} is not a crackess ConvLoRA adapter file")
    cfg = obj["config"]["lora"]
    have = lora_config(image_encoder)
    if have is None:
        inject_conv_lora(image_encoder, **cfg)
    elif have["rank"] != cfg["rank"]:
        raise CheckpointError(f"adapters have rank {cfg['rank']}, the encoder has rank {have['rank']}")
    own = image_encoder.state_dict()
    sd = obj["state_dict"]
    missing = [k for k in adapter_state_dict(image_encoder) if k not in sd]
    unexpected = [k for k in sd if k not in own]
    bad_shape = [(k, tuple(sd[k].shape), tuple(own[k].shape)) for k in sd if k in own and sd[k].shape != own[k].shape]
    if missing or unexpected or bad_shape:
        raise CheckpointMismatchError("ConvLoRA adapters", missing, unexpected, bad_shape)
    with torch.no_grad():
        for k, v in sd.items():
            own[k].copy_(v.float())
    return list(sd)


__all__ = [
    "lora_config",
    "ConvLoRA", "inject_conv_lora", "merge_conv_lora", "unmerge_conv_lora", "lora_target_names", "lora_layers",
    "lora_parameter_count", "trainable_parameter_count", "save_lora_adapters", "load_lora_adapters",
    "adapter_state_dict", "LORA_TARGETS",
]
