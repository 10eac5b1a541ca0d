"""A per-box mask-quality score: how much of what the segmenter marked in a box is a crack.

The detector's boxes on a survey frame often hold no crack (the joints between concrete slabs, the
edges of painted lines, sealed cracks, the vehicle's bonnet), and the segmenter marks something
inside almost every box it is given. This head looks again at each segmenter tile: the tile's
grey image and the final crack probability the pipeline computed for it. A small CNN predicts, for
each 16 x 16-pixel cell of the tile, the share of the cell's crack pixels that lie on a true crack
(its precision). A box's score is that precision averaged over the box's crack pixels, across every
tile the box overlaps: the predicted share of the box's mask that is real. A box on no crack
scores near 0; the pipeline drops the boxes below ``min_mask_score`` (:class:`~crackess.PipelineConfig`).

Why precision, and why a CNN of its own:

* keeping a box adds its mask to the frame's; that raises the frame's Dice when the mask is mostly
  right (its precision above about half the frame's Dice) and lowers it otherwise, so the share
  of the mask that is right is what the cut needs;
* the segmenter's own features call a slab joint a crack (that is why it marks it), so the score
  reads the pixels again with a receptive field of about 200 pixels, enough to see that a joint
  runs dead straight and a painted edge has paint beside it.

The CNN has about 0.1 M parameters and costs a few per cent of a tile; every op is a convolution,
ReLU, pooling, a matrix product or a sum, in eager calls and in the exported graph alike.
"""

from __future__ import annotations

import copy
import os
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from ..checkpoints import ConfigField, atomic_save, int_in, load_module, make_checkpoint
from ..errors import CheckpointError, InputError
from ..layers.common import conv_with, fold_bn

ARCH = "mask-score"
GREY_MEAN, GREY_STD = 0.5, 0.25        # the grey level 0..1, standardised


def box_tile_coverage(boxes: torch.Tensor, tiles: torch.Tensor, size: int, cells: int
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """How much of each of a tile's ``cells x cells`` grid cells each box covers, per axis.

    Args:
        boxes: ``(K, 4)`` XYXY original pixels.
        tiles: ``(T, 4)`` XYXY original pixels; each tile is the crop whose model frame is
            ``size`` pixels a side (scale ``size / longer side``, padded bottom and right).
        size: the segmenter's input side ``S``; ``cells``: the grid side (cells are ``S / cells``
            model pixels).

    Returns:
        ``(ry, rx)``, each ``(T, K, cells)`` in [0, 1]: the share of each cell row (column) that
        lies inside the box clipped to the tile. The share of cell ``(i, j)`` is
        ``ry[..., i] * rx[..., j]``; a box off the tile reads 0 everywhere.
    """
    t = tiles[:, None, :]                                                     # (T, 1, 4)
    b = boxes[None, :, :]                                                     # (1, K, 4)
    scale = size / torch.maximum(tiles[:, 2] - tiles[:, 0], tiles[:, 3] - tiles[:, 1]).clamp_min(1e-6)
    scale = scale[:, None]                                                    # (T, 1)
    edges = torch.arange(cells + 1, dtype=boxes.dtype, device=boxes.device) * (size / cells)

    def axis(lo_i: int, hi_i: int) -> torch.Tensor:
        lo = (torch.maximum(b[..., lo_i], t[..., lo_i]) - t[..., lo_i]) * scale      # (T, K) model px
        hi = (torch.minimum(b[..., hi_i], t[..., hi_i]) - t[..., lo_i]) * scale
        a = torch.maximum(lo[..., None], edges[:-1])                                 # (T, K, cells)
        z = torch.minimum(hi[..., None], edges[1:])
        return (z - a).clamp_min(0) / (size / cells)

    return axis(1, 3), axis(0, 2)


def box_sum(maps: torch.Tensor, ry: torch.Tensor, rx: torch.Tensor) -> torch.Tensor:
    """``sum_ij maps[t, f, i, j] * ry[t, k, i] * rx[t, k, j]`` -> ``(T, K, F)``.

    A batched matrix product and a product-sum (MatMul, Mul, ReduceSum in a graph): TensorRT's
    Einsum takes two operands at most, and this is a three-operand contraction."""
    rows = torch.matmul(ry[:, None], maps)                       # (T, 1, K, n) @ (T, F, n, n) -> (T, F, K, n)
    return (rows * rx[:, None]).sum(-1).transpose(1, 2)


def box_score_sums(cell_logits: torch.Tensor, final: torch.Tensor, boxes: torch.Tensor, tiles: torch.Tensor,
                   size: int, threshold: float) -> torch.Tensor:
    """Per tile and box, the two sums a box's score is the ratio of.

    Args:
        cell_logits: ``(T, 1, n, n)`` the head's per-cell precision logits.
        final: ``(T, 1, S, S)`` the tiles' final crack logits; a pixel is crack above ``threshold``.
        boxes ``(K, 4)``, tiles ``(T, 4)``: original pixels; ``size``: ``S``.

    Returns:
        ``(T, K, 2)``: ``[sum(r c sigmoid(z)), sum(r c)]`` over cells, with ``r`` the cell's share
        inside the box and ``c`` its crack pixels. Sums add up over tiles, so a box that spans
        tiles is read whole, and a graph can run tiles in chunks (zeros for a tile it did not run).
    """
    n = int(cell_logits.shape[-1])
    s = int(final.shape[-1])
    if cell_logits.dim() != 4 or final.dim() != 4 or s % n or final.shape[0] != cell_logits.shape[0]:
        raise InputError(f"box_score_sums: need cell logits (T, 1, n, n) and final logits (T, 1, S, S) with S a "
                         f"multiple of n, got {tuple(cell_logits.shape)} and {tuple(final.shape)}")
    crack = F.avg_pool2d((final.float() > threshold).float(), s // n) * float((s // n) ** 2)   # (T, 1, n, n)
    ry, rx = box_tile_coverage(boxes, tiles, size, n)
    maps = torch.cat([crack * torch.sigmoid(cell_logits.float()), crack], 1)                   # (T, 2, n, n)
    return box_sum(maps, ry, rx)


def scores_from_sums(sums: torch.Tensor) -> torch.Tensor:
    """``(K, 2)`` summed :func:`box_score_sums` -> ``(K,)`` scores in [0, 1] (0 for a box with no
    crack pixel: dropping it changes nothing)."""
    return sums[:, 0] / sums[:, 1].clamp_min(1e-6)


def head_inputs(grey: torch.Tensor, prob: torch.Tensor) -> torch.Tensor:
    """The head's input ``(T, 2, S, S)``: the standardised grey level of ``grey (T, S, S)`` (0..1)
    and the crack probability ``prob (T, S, S)`` (0..1; the pipeline's is
    ``sigmoid(final - mask_threshold)``, so a pixel is crack above 0.5)."""
    g = (grey.float() - GREY_MEAN) / GREY_STD
    return torch.stack([g, prob.float()], 1)


def _cbr(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, dilation, dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class MaskScoreHead(nn.Module):
    """``(T, 2, S, S)`` (:func:`head_inputs`) -> ``(T, 1, S / 16, S / 16)`` precision logits.

    Four stride-2 convolutions to the 16-pixel cells, two dilated ones (dilation 2 and 4) that let
    each cell see about 200 pixels around it, and a 1 x 1 convolution to one logit per cell.
    ``sigmoid(logit)`` is the predicted share of the cell's crack pixels that lie on a true crack.
    """

    def __init__(self, width: int = 16):
        super().__init__()
        if isinstance(width, bool) or not isinstance(width, int) or width < 1:
            raise InputError(f"width must be a positive integer, got {width!r}")
        self.width = width
        w = width
        self.body = nn.Sequential(_cbr(2, w, 2), _cbr(w, 2 * w, 2), _cbr(2 * w, 3 * w, 2), _cbr(3 * w, 4 * w, 2),
                                  _cbr(4 * w, 4 * w, 1, 2), _cbr(4 * w, 4 * w, 1, 4))
        self.out = nn.Conv2d(4 * w, 1, 1)
        #: the ``min_mask_score`` recorded in the file (chosen for these weights), or ``None``
        self.min_mask_score: float | None = None

    #: model pixels per output cell
    CELL = 16

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != 2 or x.shape[-1] % self.CELL or x.shape[-2] % self.CELL:
            raise InputError(f"MaskScoreHead expects (T, 2, S, S) with S a multiple of {self.CELL}, "
                             f"got {tuple(x.shape)}")
        return self.out(self.body(x))

    @property
    def is_fused(self) -> bool:
        return not any(isinstance(m, nn.BatchNorm2d) for m in self.modules())

    def fused(self) -> "MaskScoreHead":
        """An inference copy with every BatchNorm folded into its convolution (same function in
        eval mode; its keys differ, so it cannot be saved); ``self`` is left unchanged."""
        head = copy.deepcopy(self).eval()
        for seq in head.body:
            assert isinstance(seq, nn.Sequential)
            conv, bn = seq[0], seq[1]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                w, b = fold_bn(conv.weight, conv.bias, bn)
                seq[0], seq[1] = conv_with(conv, w, b), nn.Identity()
        return head

    @property
    def config(self) -> dict[str, int]:
        return {"width": self.width}

    def save(self, path: str | os.PathLike, *, half: bool = False, meta: dict | None = None) -> None:
        """Write the head; ``meta`` beside it (its :attr:`min_mask_score` unless ``meta`` sets one)."""
        if self.is_fused:
            raise CheckpointError("cannot save a fused MaskScoreHead: save the head it was made from")
        meta = dict(meta or {})
        if self.min_mask_score is not None:
            meta.setdefault("min_mask_score", float(self.min_mask_score))
        atomic_save(make_checkpoint(ARCH, self.state_dict(), self.config, meta, half=half), path)

    CONFIG_SCHEMA: ClassVar[tuple[ConfigField, ...]] = (
        ConfigField("width", int_in(1, 256), "an integer in [1, 256]"),
    )

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike) -> "MaskScoreHead":
        """Load a file written by :meth:`save` (``weights_only`` reading, CPU, strict keys); the
        file's ``min_mask_score`` becomes :attr:`min_mask_score`."""
        return load_module(path, arch=ARCH, schema=cls.CONFIG_SCHEMA, build=cls._from_config,
                           model_name="MaskScoreHead", settings=("min_mask_score",),
                           hint="Expected a crackess mask_score.pt (crackess train mask-score).")

    @classmethod
    def _from_config(cls, cfg: dict[str, Any]) -> "MaskScoreHead":
        return cls(**cfg)


__all__ = ["MaskScoreHead", "box_tile_coverage", "box_sum", "box_score_sums", "scores_from_sums", "head_inputs"]
