"""Test-only export wrappers of the segmenter's encoder and decoder (the pipeline exports them inside
its one graph; these check each part against eager code alone)."""

from __future__ import annotations

import torch
from torch import nn

from crackess.segment.edge_sam import EdgeSAM

ENCODER_IO = (["image"], ["image_embeddings"])
DECODER_IO = (["image_embeddings", "point_coords", "point_labels"], ["low_res_masks", "iou_predictions"])


class SegmenterEncoderGraph(nn.Module):
    """``image (B, 3, H, W)`` normalised + padded -> ``image_embeddings (B, 256, H/16, W/16)``."""

    def __init__(self, model: EdgeSAM):
        super().__init__()
        self.encoder = model.image_encoder

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.encoder(image)


class SegmenterDecoderGraph(nn.Module):
    """Prompt encoder + mask decoder with every prompt as a labelled point.

    ``point_coords (B, N, 2)`` in the 1024 frame; ``point_labels (B, N)``:
    1 positive, 0 negative, -1 padding, 2 box top-left, 3 box bottom-right.
    A box is two points labelled 2 and 3, which gives exactly the box path;
    no padding point is added. Outputs all four masks ``(B, 4, 256, 256)``
    and IoU scores ``(B, 4)``.
    """

    def __init__(self, model: EdgeSAM):
        super().__init__()
        self.prompt_encoder = model.prompt_encoder
        self.mask_decoder = model.mask_decoder

    def forward(self, image_embeddings, point_coords, point_labels):
        pe = self.prompt_encoder
        sparse = pe.embed_points(point_coords, point_labels, pad=False)
        b = point_coords.shape[0]
        h, w = pe.image_embedding_size
        dense = pe.no_mask_embed.weight.reshape(1, -1, 1, 1).expand(b, -1, h, w)
        return self.mask_decoder.predict_masks(image_embeddings, pe.get_dense_pe(), sparse, dense)
