"""A per-box mask-quality score: "is what the segmenter marked in this box a crack?"

The detector's boxes on a survey frame often hold no crack (lane-line edges, sealed cracks, joints,
the vehicle's bonnet), and the segmenter marks something inside almost every box it is given. This
head reads what the segmenter already computed for the box, and predicts how well the box's mask
matches the true cracks inside it (its Dice there; 0 for a box on no crack). The pipeline drops the
boxes whose score is below ``min_mask_score`` (:class:`~crackess.PipelineConfig`).

What it reads, per box and per segmenter tile the box overlaps (all in the tile's model frame):

* the image embedding ``(T, C, n, n)`` averaged over the box (what the box looks like), and
  averaged over the box weighted by the decoder's crack probability (what the segmenter marked);
* the share of the box the mask covers and its mean probability, on the decoder's ``L x L`` grid;

summed over tiles (so a box that spans tiles is read whole), plus the detector's confidence and the
box's size. Those features go through a two-layer MLP. Everything is static-shape tensor code: the
same functions run in eager calls and in the exported graph, and a box on no tile reads zeros.

The segmenter is never changed: the head trains on cached features (``crackess train mask-score``).
"""

from __future__ import annotations

import os
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from ..checkpoints import ConfigField, atomic_save, int_in, is_bool, load_module, make_checkpoint
from ..errors import InputError

ARCH = "mask-score"

#: Scalar features after the two pooled embeddings, in this order (``box_features``).
SCALAR_FEATURES = ("mask_share", "mask_prob", "mask_prob_cells", "log_mask_px", "det_score", "log_w", "log_h",
                   "hr_share", "log_width", "contrast", "ring_contrast", "mask_grey", "box_grey", "box_spread",
                   "log_extent", "thinness")
#: How many numbers :func:`box_image_sums` gives per tile and box.
IMAGE_SUMS = 15


def box_tile_coverage(boxes: torch.Tensor, tiles: torch.Tensor, size: int, cells: int
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """How much of each of a tile's ``cells x cells`` grid cells each box covers, per axis.

    Args:
        boxes: ``(K, 4)`` XYXY original pixels.
        tiles: ``(T, 4)`` XYXY original pixels; each tile is the crop whose model frame is
            ``size`` pixels a side (scale ``size / longer side``, padded bottom and right).
        size: the segmenter's input side ``S``; ``cells``: the grid side (``S`` must be a
            multiple of it in practice; cells are ``S / cells`` model pixels).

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


def _box_sum(maps: torch.Tensor, ry: torch.Tensor, rx: torch.Tensor) -> torch.Tensor:
    """``sum_ij maps[t, f, i, j] * ry[t, k, i] * rx[t, k, j]`` -> ``(T, K, F)``.

    As a batched matrix product and a product-sum (MatMul, Mul, ReduceSum in a graph): TensorRT's
    Einsum takes two operands at most, and this is a three-operand contraction."""
    rows = torch.matmul(ry[:, None], maps)                       # (T, 1, K, n) @ (T, F, n, n) -> (T, F, K, n)
    return (rows * rx[:, None]).sum(-1).transpose(1, 2)


def box_feature_sums(emb: torch.Tensor, low: torch.Tensor, boxes: torch.Tensor, tiles: torch.Tensor,
                     size: int, threshold: float) -> torch.Tensor:
    """Per tile and box, the sums :func:`box_features` turns into a box's features.

    Args:
        emb: ``(T, C, n, n)`` the tiles' image embeddings.
        low: ``(T, 1, L, L)`` the tiles' decoder logits (``M'``), ``L`` a multiple of ``n``.
        boxes: ``(K, 4)``, tiles ``(T, 4)``: original pixels.
        threshold: the logit above which a pixel is crack.

    Returns:
        ``(T, K, 2 C + 5)``: ``[sum(E r), sum(E r p), sum(r), sum(r p), sum(r_L), sum(r_L [l > thr]),
        sum(r_L sigmoid(l))]`` with ``r`` a cell's share inside the box (embedding grid), ``p`` the
        cell's mean crack probability and ``r_L`` the share on the decoder grid. Sums over tiles
        add up, so a graph can run the tiles in chunks (zeros for a tile it did not run).
    """
    n, lsz = int(emb.shape[-1]), int(low.shape[-1])
    if emb.dim() != 4 or low.dim() != 4 or low.shape[0] != emb.shape[0] or lsz % n:
        raise InputError(f"box_feature_sums: need emb (T, C, n, n) and low (T, 1, L, L) with L a multiple of n, "
                         f"got {tuple(emb.shape)} and {tuple(low.shape)}")
    low = low.float()
    prob = torch.sigmoid(low)
    p_cells = F.avg_pool2d(prob, lsz // n)[:, 0]                                     # (T, n, n)
    ry, rx = box_tile_coverage(boxes, tiles, size, n)                                 # (T, K, n)
    e = emb.float()
    # sums over cells of E * ry (x) rx, separable: the rows, then the columns
    cells = torch.cat([e, e * p_cells[:, None], p_cells[:, None]], 1)                  # (T, 2C + 1, n, n)
    on_cells = _box_sum(cells, ry, rx)
    r_sum = ry.sum(-1) * rx.sum(-1)                                                   # (T, K)
    ly, lx = box_tile_coverage(boxes, tiles, size, lsz)
    pos = (low[:, 0] > threshold).to(ly.dtype)
    on_low = _box_sum(torch.stack([pos, prob[:, 0]], 1), ly, lx)                      # (T, K, 2)
    rl_sum = ly.sum(-1) * lx.sum(-1)
    c = int(e.shape[1])
    return torch.cat([on_cells[..., :2 * c], r_sum[..., None], on_cells[..., 2 * c:], rl_sum[..., None], on_low], -1)


def box_image_sums(grey: torch.Tensor, final: torch.Tensor, boxes: torch.Tensor, tiles: torch.Tensor, size: int,
                   threshold: float, ring: int = 7) -> torch.Tensor:
    """Per tile and box, sums over the final mask at full tile resolution and the image under it.

    A crack is a thin line darker than the road on both sides of it; the false cracks the
    segmenter marks on survey frames are mostly wide (wet patches, shadows), or lie along the edge
    of something bright (a painted line, a kerb). These sums describe both.

    Args:
        grey: ``(T, S, S)`` the tiles' crops, grey level 0..1 (model frame).
        final: ``(T, 1, S, S)`` the tiles' final logits; a pixel is crack above ``threshold``.
        boxes ``(K, 4)``, tiles ``(T, 4)``: original pixels; ``ring``: the odd side of the square
            around the mask whose pixels are its surroundings.

    Returns:
        ``(T, K, 15)``: box-weighted sums of ``[m, m g, m g^2, r, r g, r g^2, g, g^2, e, 1]`` with
        ``m`` the mask, ``r`` its surroundings (dilated minus itself), ``g`` the grey level and
        ``e`` the mask's boundary pixels, then the mask's moments ``[m x, m y, m x^2, m y^2, m x y]``
        with ``(x, y)`` the pixel's offset from the box's centre in tile sides (a joint between
        concrete slabs or a painted line's edge is straight; a crack wanders); sums add up over
        tiles.
    """
    if grey.dim() != 3 or final.dim() != 4 or final.shape[-1] != grey.shape[-1]:
        raise InputError(f"box_image_sums: need grey (T, S, S) and final (T, 1, S, S), got {tuple(grey.shape)} "
                         f"and {tuple(final.shape)}")
    m = (final.float() > threshold).float()
    dil = F.max_pool2d(m, ring, 1, ring // 2)
    ero = -F.max_pool2d(-m, 3, 1, 1)
    m, r, e = m[:, 0], (dil - m)[:, 0], (m - ero)[:, 0]
    g = grey.float()
    n = int(grey.shape[-1])
    ly, lx = box_tile_coverage(boxes, tiles, size, n)
    u = torch.arange(n, dtype=ly.dtype, device=ly.device) / n
    ux, uy = u[None, None, :], u[None, :, None]                                        # tile-frame coordinates
    maps = torch.stack([m, m * g, m * g * g, r, r * g, r * g * g, g, g * g, e, torch.ones_like(m),
                        m * ux, m * uy, m * ux * ux, m * uy * uy, m * ux * uy], 1)       # (T, 15, S, S)
    sums = _box_sum(maps, ly, lx)                                                       # (T, K, 15)
    # moments about the box centre, in tile sides: each tile's pixel (i, j) lies at
    # (tile origin - box centre) / side + (j, i) / S
    side = torch.maximum(tiles[:, 2] - tiles[:, 0], tiles[:, 3] - tiles[:, 1]).clamp_min(1e-6)[:, None]
    ox = (tiles[:, None, 0] - (boxes[None, :, 0] + boxes[None, :, 2]) / 2) / side         # (T, K)
    oy = (tiles[:, None, 1] - (boxes[None, :, 1] + boxes[None, :, 3]) / 2) / side
    s0, sj, si, sjj, sii, sij = sums[..., 0], sums[..., 10], sums[..., 11], sums[..., 12], sums[..., 13], sums[..., 14]
    mx = ox * s0 + sj
    my = oy * s0 + si
    mxx = ox * ox * s0 + 2 * ox * sj + sjj
    myy = oy * oy * s0 + 2 * oy * si + sii
    mxy = ox * oy * s0 + ox * si + oy * sj + sij
    return torch.cat([sums[..., :10], torch.stack([mx, my, mxx, myy, mxy], -1)], -1)


def box_features(sums: torch.Tensor, scores: torch.Tensor, boxes: torch.Tensor, tile_px: float,
                 low_px: float, image_sums: torch.Tensor | None = None, px: float = 1.0) -> torch.Tensor:
    """A box's features from its tiles' summed :func:`box_feature_sums` ``(K, 2 C + 5)``.

    ``scores (K,)``: detector confidences (1 for caller boxes); ``boxes (K, 4)`` original pixels;
    ``tile_px``: the segmenter tile's side in original pixels (box sizes are read against it);
    ``low_px``: original pixels per decoder-grid cell; ``image_sums (K, 15)``: the summed
    :func:`box_image_sums` (zeros when ``None``), ``px`` original pixels per tile pixel.
    Returns ``(K, 2 C + len(SCALAR_FEATURES))``.
    """
    c = (sums.shape[-1] - 5) // 2
    e_box, e_mask = sums[:, :c], sums[:, c:2 * c]
    r, rp, rl, pos, prob = sums[:, 2 * c:].unbind(-1)
    eps = 1e-6
    box_mean = e_box / r.clamp_min(eps)[:, None]
    mask_mean = e_mask / rp.clamp_min(eps)[:, None]
    w = (boxes[:, 2] - boxes[:, 0]).clamp_min(1.0)
    h = (boxes[:, 3] - boxes[:, 1]).clamp_min(1.0)
    scalars = torch.stack([pos / rl.clamp_min(eps), prob / rl.clamp_min(eps), rp / r.clamp_min(eps),
                           torch.log1p(pos * low_px * low_px), scores.to(sums.dtype),
                           torch.log(w / tile_px), torch.log(h / tile_px)], -1)
    if image_sums is None:
        image_sums = sums.new_zeros(sums.shape[0], IMAGE_SUMS)
    m, mg, mg2, r, rg, rg2, g, g2, e, area, mx, my, mxx, myy, mxy = image_sums.float().unbind(-1)
    mean = lambda a, b: a / b.clamp_min(eps)                   # noqa: E731
    mask_g, ring_g, box_g = mean(mg, m), mean(rg, r), mean(g, area)
    box_sd = (mean(g2, area) - box_g * box_g).clamp_min(0).sqrt()
    ring_sd = (mean(rg2, r) - ring_g * ring_g).clamp_min(0).sqrt()
    has = (m > 0.5).to(sums.dtype)
    # the mask's spread along and across its main axis (eigenvalues of its 2 x 2 covariance)
    cx, cy = mean(mx, m), mean(my, m)
    vxx = (mean(mxx, m) - cx * cx).clamp_min(0)
    vyy = (mean(myy, m) - cy * cy).clamp_min(0)
    vxy = mean(mxy, m) - cx * cy
    half_tr, det = (vxx + vyy) / 2, vxx * vyy - vxy * vxy
    root = (half_tr * half_tr - det).clamp_min(0).sqrt()
    l1, l2 = half_tr + root, (half_tr - root).clamp_min(0)
    image = torch.stack([mean(m, area),
                         torch.log1p(2 * mean(m, e) * has),                  # mean width: area / half perimeter
                         (ring_g - mask_g) / (box_sd + 0.02) * has,
                         ring_sd / (box_sd + 0.02) * has,
                         mask_g * has, box_g, box_sd,
                         torch.log(l1.sqrt() + 1e-3) * has,
                         (l2 / (l1 + 1e-6)).sqrt() * has], -1)
    return torch.cat([box_mean, mask_mean, scalars, image], -1)


class MaskScoreHead(nn.Module):
    """Box features ``(K, F)`` (:func:`box_features`) -> mask-quality logits ``(K,)``.

    ``sigmoid(logit)`` is the predicted Dice of the box's mask with the true cracks inside the box
    (0: no crack there). The features are standardised with statistics of the training set
    (buffers, stored in the file), then a two-layer MLP; ``embeddings=False`` reads the scalar
    features only (the last ``len(SCALAR_FEATURES)``).
    """

    feat_mean: torch.Tensor
    feat_std: torch.Tensor

    def __init__(self, embed_dim: int = 256, hidden: int = 64, embeddings: bool = True):
        super().__init__()
        self.config = {"embed_dim": embed_dim, "hidden": hidden, "embeddings": embeddings}
        self.embed_dim, self.embeddings = int(embed_dim), bool(embeddings)
        #: the ``min_mask_score`` recorded in the file (chosen for these weights), or ``None``
        self.min_mask_score: float | None = None
        nf = 2 * embed_dim + len(SCALAR_FEATURES)
        self.register_buffer("feat_mean", torch.zeros(nf))
        self.register_buffer("feat_std", torch.ones(nf))
        used = nf if embeddings else len(SCALAR_FEATURES)
        self.mlp = nn.Sequential(nn.Linear(used, hidden), nn.ReLU(), nn.Dropout(0.2), nn.Linear(hidden, 1))

    @property
    def num_features(self) -> int:
        return int(self.feat_mean.shape[0])

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if features.dim() != 2 or features.shape[1] != self.num_features:
            raise InputError(f"MaskScoreHead expects (K, {self.num_features}) features, got {tuple(features.shape)}")
        x = (features.to(self.feat_mean.dtype) - self.feat_mean) / self.feat_std
        if not self.embeddings:
            x = x[:, 2 * self.embed_dim:]
        return self.mlp(x)[:, 0]

    def score(self, features: torch.Tensor) -> torch.Tensor:
        """``(K,)`` scores in [0, 1]."""
        return torch.sigmoid(self(features))

    def set_normalisation(self, features: torch.Tensor) -> None:
        """Standardise with the mean and spread of ``(N, F)`` training features."""
        self.feat_mean.copy_(features.mean(0))
        self.feat_std.copy_(features.std(0).clamp_min(1e-4))

    def save(self, path: str | os.PathLike, *, half: bool = False, meta: dict | None = None) -> None:
        """Write the head; ``meta`` beside it (its :attr:`min_mask_score` unless ``meta`` sets one)."""
        meta = dict(meta or {})
        if self.min_mask_score is not None:
            meta.setdefault("min_mask_score", float(self.min_mask_score))
        atomic_save(make_checkpoint(ARCH, self.state_dict(), self.config, meta, half=half), path)

    CONFIG_SCHEMA: ClassVar[tuple[ConfigField, ...]] = (
        ConfigField("embed_dim", int_in(1, 4096), "an integer in [1, 4096]"),
        ConfigField("hidden", int_in(1, 4096), "an integer in [1, 4096]"),
        ConfigField("embeddings", is_bool, "true or false"),
    )

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike) -> "MaskScoreHead":
        """Load a file written by :meth:`save` (``weights_only`` reading, CPU, strict keys)."""
        return load_module(path, arch=ARCH, schema=cls.CONFIG_SCHEMA, build=cls._from_config,
                           model_name="MaskScoreHead", settings=("min_mask_score",),
                           hint="Expected a crackess mask_score.pt (crackess train mask-score).")

    @classmethod
    def _from_config(cls, cfg: dict[str, Any]) -> "MaskScoreHead":
        return cls(**cfg)


__all__ = ["MaskScoreHead", "box_tile_coverage", "box_feature_sums", "box_image_sums", "box_features", "SCALAR_FEATURES"]
