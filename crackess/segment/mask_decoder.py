"""SAM's mask decoder (EdgeSAM keeps it unchanged).

Output selection follows segment-anything: ``multimask_output=False`` gives
mask 0, ``True`` gives masks 1..3. EdgeSAM's integer form is accepted too
(1, 3, or 4 = all four).
"""

from __future__ import annotations

import torch
from torch import nn

from ..layers.common import GELU, MLP, LayerNorm2d
from .transformer import TwoWayTransformer


class MaskDecoder(nn.Module):
    def __init__(self, transformer_dim: int = 256, transformer: nn.Module | None = None,
                 num_multimask_outputs: int = 3, iou_head_depth: int = 3, iou_head_hidden_dim: int = 256):
        super().__init__()
        self.transformer_dim = transformer_dim
        self.transformer = transformer if transformer is not None else TwoWayTransformer(embedding_dim=transformer_dim)
        self.num_multimask_outputs = num_multimask_outputs
        self.iou_token = nn.Embedding(1, transformer_dim)
        self.num_mask_tokens = num_multimask_outputs + 1
        self.mask_tokens = nn.Embedding(self.num_mask_tokens, transformer_dim)
        self.output_upscaling = nn.Sequential(
            nn.ConvTranspose2d(transformer_dim, transformer_dim // 4, kernel_size=2, stride=2),
            LayerNorm2d(transformer_dim // 4),
            GELU(),
            nn.ConvTranspose2d(transformer_dim // 4, transformer_dim // 8, kernel_size=2, stride=2),
            GELU(),
        )
        self.output_hypernetworks_mlps = nn.ModuleList(
            MLP(transformer_dim, transformer_dim, transformer_dim // 8, 3) for _ in range(self.num_mask_tokens)
        )
        self.iou_prediction_head = MLP(transformer_dim, iou_head_hidden_dim, self.num_mask_tokens, iou_head_depth)

    def forward(self, image_embeddings: torch.Tensor, image_pe: torch.Tensor, sparse_prompt_embeddings: torch.Tensor,
                dense_prompt_embeddings: torch.Tensor, multimask_output: bool | int = True):
        """Predict masks for ``B`` prompt sets.

        Args:
            image_embeddings: ``(1, C, 64, 64)`` shared by all prompt sets, or
                ``(B, C, 64, 64)`` with one embedding per prompt set (crops).
            image_pe: ``(1, C, 64, 64)`` dense positional encoding.
            sparse_prompt_embeddings: ``(B, T, C)``.
            dense_prompt_embeddings: ``(B, C, 64, 64)``.
            multimask_output: see the module docstring.

        Returns:
            ``(low_res_logits (B, M, 256, 256), iou_pred (B, M))`` with M = 1,
            3 or 4.
        """
        masks, iou_pred = self.predict_masks(image_embeddings, image_pe, sparse_prompt_embeddings, dense_prompt_embeddings)
        sl = self._selection(multimask_output)
        return masks[:, sl], iou_pred[:, sl]

    @staticmethod
    def _selection(multimask_output: bool | int) -> slice:
        if isinstance(multimask_output, bool):
            return slice(1, None) if multimask_output else slice(0, 1)
        if multimask_output == 1:
            return slice(0, 1)
        if multimask_output == 3:
            return slice(1, None)
        if multimask_output == 4:
            return slice(0, None)
        raise ValueError(f"multimask_output must be a bool or 1, 3 or 4, got {multimask_output!r}")

    def predict_masks(self, image_embeddings, image_pe, sparse_prompt_embeddings, dense_prompt_embeddings):
        """All four masks and IoU scores, ``(B, 4, 256, 256)`` and ``(B, 4)``."""
        b = sparse_prompt_embeddings.shape[0]
        output_tokens = torch.cat([self.iou_token.weight, self.mask_tokens.weight], dim=0)
        output_tokens = output_tokens.unsqueeze(0).expand(b, -1, -1)
        tokens = torch.cat((output_tokens, sparse_prompt_embeddings), dim=1)

        # expand, not repeat_interleave: the latter exports as OneHot/Tile, which TensorRT rejects.
        # Equal batches first: a graph traced with one tile must stay right for any tile count.
        if image_embeddings.shape[0] == b:
            src = image_embeddings
        elif image_embeddings.shape[0] == 1:
            src = image_embeddings.expand(b, -1, -1, -1)
        else:
            raise ValueError(
                f"image_embeddings batch {image_embeddings.shape[0]} must be 1 or equal the prompt batch {b}"
            )
        src = src + dense_prompt_embeddings
        pos_src = image_pe.expand(b, -1, -1, -1)
        _, c, h, w = src.shape

        hs, src = self.transformer(src, pos_src, tokens)
        iou_token_out = hs[:, 0, :]
        mask_tokens_out = hs[:, 1:1 + self.num_mask_tokens, :]

        src = src.transpose(1, 2).reshape(b, c, h, w)
        upscaled = self.output_upscaling(src)
        hyper_in = torch.stack(
            [mlp(mask_tokens_out[:, i, :]) for i, mlp in enumerate(self.output_hypernetworks_mlps)], dim=1
        )
        _, uc, uh, uw = upscaled.shape
        # (the mask count, not -1: an empty prompt batch has no size to infer)
        masks = (hyper_in @ upscaled.reshape(b, uc, uh * uw)).reshape(b, self.num_mask_tokens, uh, uw)
        iou_pred = self.iou_prediction_head(iou_token_out)
        return masks, iou_pred


__all__ = ["MaskDecoder"]
