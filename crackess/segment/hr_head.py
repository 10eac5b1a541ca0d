"""A light high-resolution mask head: decoder logits at ``S / 4`` -> crack logits at ``S``.

SAM's decoder predicts a ``S / 4`` grid (64 x 64 for a 256-pixel crop), so
a crack 4 pixels wide is at most one mask pixel wide there, and bilinear
upsampling turns it into a band several pixels too wide. In the spirit of
HQ-SAM, this head fuses three inputs to predict the mask at full crop
resolution:

* the normalised crop itself (``(B, 3, S, S)``: where the dark line really is);
* the encoder's first-stage features (stride 4, 48 channels for RepViT-M1);
* the decoder's low-resolution logits (``(B, 1, S / 4, S / 4)``: which crack).

The same weights file carries a :class:`PointMapPrompt`: CMRM's point
prompts rendered as positive and negative maps and added to the decoder's
dense prompt embedding. SAM's own point tokens reach the mask only through
attention, and a decoder trained from scratch on boxes learns to ignore them
(measured: a logit change of under 0.01 for four oracle points); a map added
on the embedding grid is a direct, spatially aligned path that trains in a
few epochs.

The head is residual: the output is the bilinearly upsampled logits plus a
correction, and the correction's last layer starts at zero, so an untrained
head returns exactly what the pipeline returned without one. It is a
separate module with its own weights file (``hr_head.pt``); official
EdgeSAM checkpoints load unchanged and simply run without it.

All ops are plain convolutions, ReLU, bilinear resizes and concatenation
(ONNX opset 17 and TensorRT 8.6+ support each of them).
"""

from __future__ import annotations

import copy
import os
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from ..checkpoints import ConfigField, atomic_save, int_in, is_bool, load_module, make_checkpoint
from ..errors import CheckpointError, InputError
from ..layers.common import GELU, LayerNorm2d, conv_with, fold_bn
from ..graph import is_exporting

ARCH = "crackess-hr-head"


def _cbr(cin: int, cout: int, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=dilation, dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def hr_head_forward_many(image_feats: torch.Tensor, early_feats: torch.Tensor, ups: list[torch.Tensor],
                         fuse: nn.Sequential, out: nn.Conv2d) -> list[torch.Tensor]:
    """The head's forward pass for several upsampled logits ``(B, 1, S, S)`` of the same crops.

    The image and early-feature parts of the first convolution are the same for all of them, so
    they are computed once; only the one-channel logits part and the layers after it run per
    logits map (batched together). The pipeline uses this for the masks before and after CMRM.
    """
    first = fuse[0]
    if not (isinstance(first, nn.Sequential) and isinstance(first[0], nn.Conv2d)):
        raise InputError(f"the head's first fusion block must start with a Conv2d, got {first!r}"[:200])
    conv = first[0]
    parts = (image_feats, early_feats, ups[0])
    # narrow by Python ints: a traced graph then slices the weight by constants and folds the
    # slices into initializers, which ONNX Runtime needs to run these convolutions in its blocked
    # (NCHWc) layout (split's strided slices, or sizes read from the activations, are not folded)
    sizes = [int(t.shape[1]) for t in parts]
    if sum(sizes) != conv.in_channels:
        raise InputError(f"the head's inputs have {sizes} channels, its first convolution reads {conv.in_channels}")
    starts = [sum(sizes[:i]) for i in range(len(sizes))]
    weights = [conv.weight.narrow(1, a, c) for a, c in zip(starts, sizes)]
    # the bias (a folded BatchNorm's) rides on the first part's convolution: no extra full-size add
    shared = F.conv2d(image_feats, weights[0], conv.bias, conv.stride, conv.padding, conv.dilation)
    shared = shared + F.conv2d(early_feats, weights[1], None, conv.stride, conv.padding, conv.dilation)
    up = ups[0] if len(ups) == 1 else torch.cat(ups, 0)
    base = shared if len(ups) == 1 else torch.cat([shared] * len(ups), 0)
    y = base + F.conv2d(up, weights[2], None, conv.stride, conv.padding, conv.dilation)
    for layer in list(first)[1:]:
        y = layer(y)
    for block in list(fuse)[1:]:
        y = block(y)
    res = up + out(y)
    return list(res.split(image_feats.shape[0], 0)) if len(ups) > 1 else [res]


def render_point_maps(points: torch.Tensor, labels: torch.Tensor, size: int, img_size: int,
                      sigma: float) -> torch.Tensor:
    """Points -> ``(B, 2, size, size)`` maps: channel 0 the positive points, 1 the negative ones,
    each a Gaussian of ``sigma`` map pixels (maximum over points); label -1 draws nothing.

    ``points (B, P, 2)`` are ``(x, y)`` in the ``img_size`` model frame (pixel centres at +0.5).
    """
    scale = size / img_size
    t = torch.arange(size, device=points.device, dtype=points.dtype) + 0.5
    px = points[..., 0:1, None] * scale                                     # (B, P, 1, 1)
    py = points[..., 1:2, None] * scale
    d2 = (t[None, None, None, :] - px) ** 2 + (t[None, None, :, None] - py) ** 2   # (B, P, size, size)
    g = torch.exp(-d2 / (2 * sigma * sigma))
    pos = (labels == 1).to(g.dtype)[..., None, None]
    neg = (labels == 0).to(g.dtype)[..., None, None]
    return torch.stack([(g * pos).amax(1), (g * neg).amax(1)], 1)


class PointMapPrompt(nn.Module):
    """Point prompts as a dense prompt: ``(B, P, 2)`` points and ``(B, P)`` labels ->
    ``(B, C, S/16, S/16)`` added to the decoder's dense embedding.

    The maps are rendered at ``S / 4`` (the decoder's mask grid) and brought to the embedding
    grid by two stride-2 convolutions, as SAM's mask prompt is. The last layer starts at zero, so
    an untrained module changes nothing.
    """

    def __init__(self, embed_dim: int = 256, sigma: float = 2.0):
        super().__init__()
        self.embed_dim, self.sigma = int(embed_dim), float(sigma)
        self.net = nn.Sequential(nn.Conv2d(2, 16, 3, stride=2, padding=1), LayerNorm2d(16), GELU(),
                                 nn.Conv2d(16, 64, 3, stride=2, padding=1), LayerNorm2d(64), GELU(),
                                 nn.Conv2d(64, embed_dim, 1))
        last = self.net[-1]
        assert isinstance(last, nn.Conv2d) and last.bias is not None
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def forward(self, points: torch.Tensor, labels: torch.Tensor, img_size: int) -> torch.Tensor:
        maps = render_point_maps(points, labels, img_size // 4, img_size, self.sigma)
        return self.net(maps)


class HRMaskHead(nn.Module):
    """Full-resolution crack logits from a crop, its early encoder features and decoder logits.

    Args:
        early_channels: channels of the encoder's stride-4 features (48 for RepViT-M1).
        width: channels of the head (16 keeps it at about 30 k parameters).

    Shapes (``S`` the crop side, a multiple of 4):
        ``image (B, 3, S, S)`` normalised as the encoder's input;
        ``early (B, C, S/4, S/4)``; ``low_res (B, 1, S/4, S/4)`` decoder logits.
        Returns ``(B, 1, S, S)`` logits in the crop's model frame.
    """

    def __init__(self, early_channels: int = 48, width: int = 16, point_prompt: bool = True):
        super().__init__()
        if early_channels < 1 or width < 1:
            raise InputError(f"early_channels and width must be >= 1, got {early_channels}, {width}")
        self.early_channels, self.width = int(early_channels), int(width)
        #: the logit threshold recorded in the file (chosen for these weights), or ``None``
        self.mask_threshold: float | None = None
        self.image_branch = nn.Sequential(_cbr(3, width), _cbr(width, width))
        self.early_proj = nn.Sequential(nn.Conv2d(early_channels, width, 1, bias=False), nn.BatchNorm2d(width),
                                        nn.ReLU(inplace=True))
        self.fuse = nn.Sequential(_cbr(2 * width + 1, width), _cbr(width, width, dilation=2),
                                  _cbr(width, width, dilation=4))
        self.out = nn.Conv2d(width, 1, 1)
        self.point_prompt = PointMapPrompt() if point_prompt else None
        # zero correction at the start: an untrained head is the plain bilinear upsampling
        nn.init.zeros_(self.out.weight)
        assert self.out.bias is not None
        nn.init.zeros_(self.out.bias)

    def forward(self, image: torch.Tensor, early: torch.Tensor, low_res: torch.Tensor) -> torch.Tensor:
        return self.forward_many(image, early, [low_res])[0]

    def forward_many(self, image: torch.Tensor, early: torch.Tensor, low_res: list[torch.Tensor]) -> list[torch.Tensor]:
        """The head on several ``(B, 1, L, L)`` logits of the same crops (the masks before and after
        CMRM): the image branch, the early projection and their part of the fusion run once."""
        if not low_res:
            raise InputError("forward_many needs at least one low-res logits map")
        if not is_exporting():
            for lr in low_res:
                self._check(image, early, lr)
        size = tuple(image.shape[-2:])
        ups = [F.interpolate(lr, size, mode="bilinear", align_corners=False) for lr in low_res]
        e = F.interpolate(self.early_proj(early), size, mode="bilinear", align_corners=False)
        return hr_head_forward_many(self.image_branch(image), e, ups, self.fuse, self.out)

    def _check(self, image: torch.Tensor, early: torch.Tensor, low_res: torch.Tensor) -> None:
        if image.dim() != 4 or image.shape[1] != 3:
            raise InputError(f"image must be (B, 3, S, S), got {tuple(image.shape)}")
        if early.dim() != 4 or early.shape[1] != self.early_channels or early.shape[0] != image.shape[0]:
            raise InputError(f"early features must be (B={image.shape[0]}, {self.early_channels}, h, w), "
                             f"got {tuple(early.shape)}")
        if low_res.dim() != 4 or low_res.shape[1] != 1 or low_res.shape[0] != image.shape[0]:
            raise InputError(f"low_res must be (B={image.shape[0]}, 1, L, L), got {tuple(low_res.shape)}")

    @property
    def is_fused(self) -> bool:
        """True for a copy made by :meth:`fused` (BatchNorm folded into the convolutions)."""
        return not any(isinstance(m, nn.BatchNorm2d) for m in self.modules())

    @torch.no_grad()
    def fused(self) -> "HRMaskHead":
        """An inference copy with every BatchNorm folded into the convolution before it.

        The head runs at full crop resolution, where eval-mode BatchNorm is a separate pass over
        ``(B, width, S, S)`` maps that costs about half as much as the convolution it follows.
        The copy computes the same function (to float rounding) in eval mode, but its state-dict
        keys differ, so it cannot be saved; ``self`` is left unchanged.
        """
        head = copy.deepcopy(self).eval()
        blocks: list[nn.Sequential] = [*head.image_branch, head.early_proj, *head.fuse]
        for seq in blocks:
            conv, bn = seq[0], seq[1]
            if not (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)):
                continue
            w, b = fold_bn(conv.weight, conv.bias, bn)
            seq[0], seq[1] = conv_with(conv, w, b), nn.Identity()
        return head

    # ------------------------------------------------------------------ weights
    @property
    def config(self) -> dict[str, int]:
        return {"early_channels": self.early_channels, "width": self.width,
                "point_prompt": self.point_prompt is not None}

    def save(self, path: str | os.PathLike, *, half: bool = False, meta: dict | None = None) -> None:
        if self.is_fused:
            raise CheckpointError("cannot save a fused HRMaskHead: its keys no longer match hr_head.pt files; "
                                  "save the head it was made from")
        meta = dict(meta or {})
        if self.mask_threshold is not None:
            meta.setdefault("mask_threshold", float(self.mask_threshold))
        atomic_save(make_checkpoint(ARCH, self.state_dict(), self.config, meta, half=half), path)

    #: The ``config`` keys a crackess hr_head.pt may record (:meth:`config`). Each one sets weight
    #: shapes or keys, so the loaders take no overrides: file > default.
    CONFIG_SCHEMA: ClassVar[tuple[ConfigField, ...]] = (
        ConfigField("early_channels", int_in(1, 1024), "an integer in [1, 1024]"),
        ConfigField("width", int_in(1, 1024), "an integer in [1, 1024]"),
        ConfigField("point_prompt", is_bool, "true or false"),
    )

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike) -> "HRMaskHead":
        """Load a file written by :meth:`save` (``weights_only`` reading, CPU, strict keys).

        Read by :func:`crackess.checkpoints.load_module`: a crackess file of another arch, or a
        config key outside :attr:`CONFIG_SCHEMA` or out of range, is a
        :class:`~crackess.CheckpointError`. Precedence as everywhere in crackess (caller explicit >
        file > default); this loader takes no config arguments, so the file's values are used and
        a key it does not record takes the constructor's default.
        """
        return cls.from_state_dict(path, source=os.fspath(path))

    @classmethod
    def from_state_dict(cls, obj: Any, source: str | None = None) -> "HRMaskHead":
        """:meth:`from_checkpoint` for what ``read_checkpoint`` returned (or a path)."""
        return load_module(obj, arch=ARCH, schema=cls.CONFIG_SCHEMA, build=lambda cfg: cls(**cfg),
                           model_name="HRMaskHead", source=source, settings=("mask_threshold",),
                           hint="Expected a crackess hr_head.pt (crackess train segmenter --hr-head).")


__all__ = ["HRMaskHead", "PointMapPrompt", "render_point_maps", "hr_head_forward_many", "ARCH"]
