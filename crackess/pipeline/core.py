"""The pipeline's tensor core: one code path for eager calls and the exported graph.

Everything here works on a single image tensor ``(1, 3, H, W)``, float RGB
on the 0..255 scale, with static shapes: the detector always returns ``K``
box rows plus a ``valid (K,)`` flag, and every later step is batched over
those rows. :class:`~crackess.Pipeline` calls it with the valid rows only;
:class:`~crackess.export.PipelineGraph` traces it with all ``K`` rows and
masks the unused ones, so the two agree row by row.

Frames: *original* pixels of the caller's image; the detector's *input*
frame (letterboxed); the segmenter's *model* frame of the full image
(longest side ``S``, padded bottom/right) and of each crop; *low-res*
frames are the decoder's ``S / 4`` grids.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..detect.letterbox import PAD_VALUE, Letterbox, boxes_to_original, letterbox_params
from ..refine.crops import (
    boxes_to_crop_frame,
    crop_images,
    crop_scale,
    crop_valid_mask,
    enlarge_boxes,
    paste_crops_max,
    sample_into_crops,
)
from ..refine.refiner import CrackMaskRefiner
from ..segment.edge_sam import EdgeSAM
from ..segment.transforms import get_preprocess_shape, postprocess_masks

FILL_LOGIT = -20.0  # logit of "certainly background" outside every box


def letterbox_tensor(image: torch.Tensor, lb: Letterbox) -> torch.Tensor:
    """``(1, 3, H, W)`` RGB 0..255 -> the detector input ``(1, 3, Hi, Wi)`` in 0..1.

    The geometry is upstream's (:func:`~crackess.detect.letterbox_params`);
    the resize is bilinear with half-pixel centres, which is what OpenCV's
    ``INTER_LINEAR`` computes up to its 8-bit rounding.
    """
    x = image
    if tuple(lb.new_hw) != tuple(lb.orig_hw):
        x = F.interpolate(x, size=tuple(lb.new_hw), mode="bilinear", align_corners=False)
    if lb.pad_top or lb.pad_bottom or lb.pad_left or lb.pad_right:
        x = F.pad(x, (lb.pad_left, lb.pad_right, lb.pad_top, lb.pad_bottom), value=float(PAD_VALUE))
    return x / 255.0


def model_input_hw(h: int, w: int, size: int) -> tuple[int, int]:
    """The image's size in the segmenter's model frame, each side at least one pixel (a 1 x 300
    strip would otherwise round its short side to 0)."""
    nh, nw = get_preprocess_shape(h, w, size)
    return max(nh, 1), max(nw, 1)


def resize_longest_tensor(image: torch.Tensor, size: int) -> torch.Tensor:
    """``(1, 3, H, W)`` -> ``(1, 3, nh, nw)``, longest side ``size`` (the segmenter's model frame).

    Large reductions first average ``n x n`` blocks (``n`` the integer part of
    the reduction), then resize bilinearly: a plain bilinear resize of a
    3500-pixel frame to 256 or 1024 would skip most pixels and break thin
    cracks into dots. Both steps are single ONNX/TensorRT ops (AveragePool,
    Resize). Dropping the last ``< n`` rows/columns in the pooling moves the
    far edge by less than one model pixel.
    """
    h, w = int(image.shape[-2]), int(image.shape[-1])
    nh, nw = model_input_hw(h, w, size)
    n = int(min(h / nh, w / nw))
    x = image
    if n >= 2:
        x = F.avg_pool2d(x, kernel_size=n, stride=n)
    if tuple(x.shape[-2:]) != (nh, nw):
        x = F.interpolate(x, size=(nh, nw), mode="bilinear", align_corners=False)
    return x


def paste_full_max(low_res: torch.Tensor, input_hw: tuple[int, int], image_hw: tuple[int, int], img_size: int,
                   valid: torch.Tensor | None = None, chunk: int = 1, fill: float = FILL_LOGIT) -> torch.Tensor:
    """Full-image decoder logits ``(K, 1, L, L)`` -> their maximum in the original frame ``(H, W)``.

    Each box through :func:`~crackess.segment.transforms.postprocess_masks`
    (bilinear to ``img_size``, crop ``input_hw``, bilinear to ``image_hw``),
    ``chunk`` boxes at a time so memory stays ``chunk x H x W``.
    """
    k = low_res.shape[0]
    fill_t = low_res.new_tensor(fill)   # a scalar: a full-size constant would be folded into exported files
    out = fill_t
    for i in range(0, k, chunk):
        m = postprocess_masks(low_res[i:i + chunk], input_hw, image_hw, img_size)[:, 0]
        if valid is not None:
            m = torch.where(valid[i:i + chunk, None, None], m, fill_t)
        out = torch.maximum(out, m.amax(0))
    return out.expand(*image_hw)


@dataclass
class Segmented:
    """What :meth:`PipelineCore.segment` returns for ``K`` boxes of one image.

    ``low_full (K, 1, L, L)``: decoder logits of the full image (``M``),
    full-image low-res frame. ``crop_logits (K, 1, L, L)``: the refined crop
    logits (``None`` when ``points == 0``), crop low-res frames. ``rois
    (K, 4)``: the enlarged boxes, original pixels. ``points (K, P, 2)``:
    CMRM's prompts in original pixels (0 where unused); ``labels (K, P)``:
    1 positive, 0 negative, -1 unused. ``input_hw``: the full image's size in
    its model frame.
    """

    low_full: torch.Tensor
    crop_logits: torch.Tensor | None
    rois: torch.Tensor
    points: torch.Tensor
    labels: torch.Tensor
    input_hw: tuple[int, int]


class PipelineCore(nn.Module):
    """Detector, segmenter and CMRM on one image tensor, static shapes throughout.

    Args:
        segmenter: the :class:`EdgeSAM` (its ``img_size`` ``S`` is the working size).
        refiner: the :class:`CrackMaskRefiner` (its ``points`` is the variant).
        detector: a YOLOv8, or ``None`` when boxes always come from the caller.
        postprocess: the detector's fixed-``K`` NMS.
        det_imgsz: the detector's letterbox size.
    """

    def __init__(self, segmenter: EdgeSAM, refiner: CrackMaskRefiner, detector: nn.Module | None = None,
                 postprocess: nn.Module | None = None, det_imgsz: int = 640):
        super().__init__()
        self.segmenter = segmenter
        self.refiner = refiner
        self.detector = detector
        self.postprocess = postprocess
        self.det_imgsz = int(det_imgsz)

    @property
    def points(self) -> int:
        return self.refiner.points

    def letterbox(self, image_hw: tuple[int, int]) -> Letterbox:
        return letterbox_params(tuple(image_hw), self.det_imgsz, mode="rect")

    def detect(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(1, 3, H, W)`` -> ``boxes (K, 4)`` original pixels (zeros in unused rows),
        ``scores (K,)`` descending (0 unused), ``valid (K,)`` bool (valid rows first)."""
        lb = self.letterbox(image.shape[-2:])
        raw = self.detector(letterbox_tensor(image, lb))
        boxes, scores, _, num, _ = self.postprocess.tensors(raw.float())
        k = scores.shape[1]
        valid = torch.arange(k, device=scores.device) < num[0]
        boxes = boxes_to_original(boxes[0], lb) * valid[:, None].to(boxes.dtype)
        return boxes, scores[0], valid

    def segment(self, image: torch.Tensor, boxes: torch.Tensor) -> Segmented:
        """Segment ``K`` boxes ``(K, 4)`` (original pixels) of ``image (1, 3, H, W)``.

        The full image goes through the encoder once and all boxes through
        the decoder in one call (``M``). With ``points > 0`` every enlarged
        box is cropped from the full-resolution image, all crops go through
        the encoder in one call and the decoder in one call (``M'``), and
        CMRM refines them.
        """
        seg = self.segmenter
        h, w = int(image.shape[-2]), int(image.shape[-1])
        s, low = seg.img_size, seg.img_size // 4
        nh, nw = model_input_hw(h, w, s)
        emb_full = seg.image_encoder(seg.preprocess(resize_longest_tensor(image, s)))
        sx, sy = nw / w, nh / h
        scale = torch.tensor([sx, sy, sx, sy], device=boxes.device, dtype=boxes.dtype)
        low_full, _ = seg.decode(emb_full, boxes=boxes * scale, multimask_output=False)   # (K, 1, L, L)
        rois = enlarge_boxes(boxes, (h, w))
        k, p = boxes.shape[0], self.points
        if p == 0:
            return Segmented(low_full, None, rois, boxes.new_zeros(k, 0, 2),
                             torch.zeros(k, 0, dtype=torch.long, device=boxes.device), (nh, nw))
        crops = crop_images(image, rois, s)
        x = (crops - seg.pixel_mean) / seg.pixel_std * crop_valid_mask(rois, s)
        emb = seg.image_encoder(x)                                                          # one call, K crops
        cboxes = boxes_to_crop_frame(boxes, rois, s)
        m2, _ = seg.decode(emb, boxes=cboxes, multimask_output=False)
        m = sample_into_crops(low_full, rois, s, low, src_scale=sx * low / s, fill=FILL_LOGIT)
        out = self.refiner(emb, cboxes, m, m2)
        cs = crop_scale(rois, s)[:, None, None]
        labels = out.prompts.labels
        pts = out.points_model / cs + rois[:, None, :2]
        pts = torch.where(labels[..., None] >= 0, pts, torch.zeros_like(pts))
        return Segmented(low_full, out.low_res, rois, pts, labels, (nh, nw))

    def paste(self, segd: Segmented, image_hw: tuple[int, int], valid: torch.Tensor | None = None,
              refined: bool = True, chunk: int = 1) -> torch.Tensor:
        """The ``(H, W)`` crack logits of the whole image: the maximum over boxes of the
        refined crop masks (``refined`` and ``points > 0``) or of the initial masks."""
        if refined and segd.crop_logits is not None:
            return paste_crops_max(segd.crop_logits, segd.rois, self.segmenter.img_size, image_hw, valid,
                                   fill=FILL_LOGIT)
        return paste_full_max(segd.low_full, segd.input_hw, image_hw, self.segmenter.img_size, valid, chunk)


__all__ = ["PipelineCore", "Segmented", "letterbox_tensor", "resize_longest_tensor",
           "paste_full_max", "model_input_hw", "FILL_LOGIT"]
