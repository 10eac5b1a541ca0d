"""Shared building blocks (conv-BN, LayerNorm2d, MLP) and ConvLoRA."""

from .common import MLP, Conv2dBN, LayerNorm2d, fold_bn

__all__ = ["MLP", "Conv2dBN", "LayerNorm2d", "fold_bn"]
