"""SAM's prompt encoder, written without data-dependent branches or boolean writes.

Coordinates are in the *model input frame*: pixels of the resized,
padded 1024x1024 image, ``(x, y)`` = (column, row), before the +0.5
pixel-centre shift that this module applies itself.
"""

from __future__ import annotations

import math
from typing import cast

import torch
from torch import nn

from ..layers.common import GELU, LayerNorm2d


class PositionEmbeddingRandom(nn.Module):
    """Random Fourier features of normalised ``(x, y)`` coordinates.

    ``positional_encoding_gaussian_matrix`` is a persistent buffer (2 x
    C/2) and must come from the checkpoint.
    """

    positional_encoding_gaussian_matrix: torch.Tensor

    def __init__(self, num_pos_feats: int = 128, scale: float = 1.0):
        super().__init__()
        self.register_buffer("positional_encoding_gaussian_matrix", scale * torch.randn((2, num_pos_feats)))

    def _pe_encoding(self, coords: torch.Tensor) -> torch.Tensor:
        """``(..., 2)`` in [0, 1] -> ``(..., C)`` as [sin, cos]."""
        coords = 2 * coords - 1
        coords = coords @ self.positional_encoding_gaussian_matrix
        coords = 2 * math.pi * coords
        return torch.cat([torch.sin(coords), torch.cos(coords)], dim=-1)

    def forward(self, size: tuple[int, int]) -> torch.Tensor:
        """Dense encoding of an ``(h, w)`` grid at cell centres -> ``(C, h, w)``."""
        h, w = size
        dev = self.positional_encoding_gaussian_matrix.device
        y = (torch.arange(h, device=dev, dtype=torch.float32) + 0.5) / h
        x = (torch.arange(w, device=dev, dtype=torch.float32) + 0.5) / w
        grid = torch.stack([x[None, :].expand(h, w), y[:, None].expand(h, w)], dim=-1)
        return self._pe_encoding(grid).permute(2, 0, 1)

    def forward_with_coords(self, coords: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
        """``(B, N, 2)`` pixel coords in an ``(H, W)`` frame -> ``(B, N, C)``."""
        scale = coords.new_tensor([1.0 / image_size[1], 1.0 / image_size[0]])
        return self._pe_encoding(coords * scale)


class PromptEncoder(nn.Module):
    """Encodes points, boxes and low-res masks into sparse and dense embeddings.

    Point labels: 1 positive, 0 negative, -1 padding (not a point). Box
    corners get embeddings 2 (top-left) and 3 (bottom-right). When points
    come without boxes, one padding point is appended, as SAM does.
    """

    def __init__(self, embed_dim: int = 256, image_embedding_size: tuple[int, int] = (64, 64),
                 input_image_size: tuple[int, int] = (1024, 1024), mask_in_chans: int = 16):
        super().__init__()
        self.embed_dim = embed_dim
        self.input_image_size = cast("tuple[int, int]", tuple(input_image_size))
        self.image_embedding_size = cast("tuple[int, int]", tuple(image_embedding_size))
        self.pe_layer = PositionEmbeddingRandom(embed_dim // 2)
        self.num_point_embeddings = 4
        self.point_embeddings = nn.ModuleList(nn.Embedding(1, embed_dim) for _ in range(4))
        self.not_a_point_embed = nn.Embedding(1, embed_dim)
        self.mask_input_size = (4 * image_embedding_size[0], 4 * image_embedding_size[1])
        self.mask_downscaling = nn.Sequential(
            nn.Conv2d(1, mask_in_chans // 4, kernel_size=2, stride=2),
            LayerNorm2d(mask_in_chans // 4),
            GELU(),
            nn.Conv2d(mask_in_chans // 4, mask_in_chans, kernel_size=2, stride=2),
            LayerNorm2d(mask_in_chans),
            GELU(),
            nn.Conv2d(mask_in_chans, embed_dim, kernel_size=1),
        )
        self.no_mask_embed = nn.Embedding(1, embed_dim)

    def _point_weight(self, i: int) -> torch.Tensor:
        """``(1, C)`` weight of point embedding ``i`` (0 negative, 1 positive, 2/3 box corners)."""
        return cast(nn.Embedding, self.point_embeddings[i]).weight

    def get_dense_pe(self) -> torch.Tensor:
        """Positional encoding of the image embedding grid, ``(1, C, 64, 64)``."""
        return self.pe_layer(self.image_embedding_size).unsqueeze(0)

    def embed_points(self, points: torch.Tensor, labels: torch.Tensor, pad: bool) -> torch.Tensor:
        """``(B, N, 2)`` coords and ``(B, N)`` labels -> ``(B, N(+1), C)``.

        Labels are compared, never used as indices, so any label tensor
        dtype works and export sees only arithmetic.
        """
        points = points + 0.5
        labels = labels.to(points.dtype)
        if pad:
            b = points.shape[0]
            points = torch.cat([points, points.new_zeros(b, 1, 2)], dim=1)
            labels = torch.cat([labels, labels.new_full((b, 1), -1.0)], dim=1)
        pe = self.pe_layer.forward_with_coords(points, self.input_image_size)
        lab = labels.unsqueeze(-1)
        is_pad = (lab == -1).to(pe.dtype)
        pe = pe * (1.0 - is_pad) + is_pad * self.not_a_point_embed.weight
        for i in range(self.num_point_embeddings):
            pe = pe + (lab == i).to(pe.dtype) * self._point_weight(i)
        return pe

    def embed_boxes(self, boxes: torch.Tensor) -> torch.Tensor:
        """``(B, 4)`` XYXY -> ``(B, 2, C)`` corner tokens."""
        corners = (boxes + 0.5).reshape(-1, 2, 2)
        pe = self.pe_layer.forward_with_coords(corners, self.input_image_size)
        corner_embed = torch.cat([self._point_weight(2), self._point_weight(3)], dim=0)
        return pe + corner_embed.unsqueeze(0)

    def embed_masks(self, masks: torch.Tensor) -> torch.Tensor:
        """``(B, 1, 256, 256)`` low-res logits -> ``(B, C, 64, 64)``."""
        return self.mask_downscaling(masks)

    def forward(self, points: tuple[torch.Tensor, torch.Tensor] | None = None, boxes: torch.Tensor | None = None,
                masks: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns ``(sparse (B, T, C), dense (B, C, 64, 64))``.

        ``T`` is the number of point tokens (plus one padding point when no
        box is given) plus 2 per box. The batch size comes from the points,
        else the boxes, else the masks, else 1.
        """
        bs = self._batch_size(points, boxes, masks)
        ref = self._point_weight(0)
        sparse = ref.new_empty((bs, 0, self.embed_dim))
        if points is not None:
            coords, labels = points
            sparse = torch.cat([sparse, self.embed_points(coords, labels, pad=boxes is None)], dim=1)
        if boxes is not None:
            sparse = torch.cat([sparse, self.embed_boxes(boxes)], dim=1)
        if masks is not None:
            dense = self.embed_masks(masks)
        else:
            h, w = self.image_embedding_size
            dense = self.no_mask_embed.weight.reshape(1, -1, 1, 1).expand(bs, -1, h, w)
        return sparse, dense

    @staticmethod
    def _batch_size(points, boxes, masks) -> int:
        if points is not None:
            return points[0].shape[0]
        if boxes is not None:
            return boxes.shape[0]
        if masks is not None:
            return masks.shape[0]
        return 1


__all__ = ["PromptEncoder", "PositionEmbeddingRandom"]
