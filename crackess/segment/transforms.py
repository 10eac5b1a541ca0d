"""Resizing between the original image frame and the 1024 model frame.

* original frame: pixels of the caller's image, ``(x, y)`` = (column, row).
* model frame: pixels of the image resized so its longest side is 1024 and
  zero-padded at the bottom and right to 1024x1024.

The image's size there is :func:`model_input_hw` (each side at least one pixel), for both
resizes: :func:`resize_longest_side` (PIL, NumPy: the predictor and the trainers) and
:func:`resize_longest_tensor` (torch, traceable: the pipeline).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image


def get_preprocess_shape(h: int, w: int, long_side: int = 1024) -> tuple[int, int]:
    """``(new_h, new_w)`` with the longest side ``long_side``, rounded half up (upstream's rule: a
    short side under half a pixel rounds to 0; :func:`model_input_hw` is the clamped size every
    resize here uses)."""
    scale = long_side * 1.0 / max(h, w)
    return int(h * scale + 0.5), int(w * scale + 0.5)


def model_input_hw(h: int, w: int, size: int) -> tuple[int, int]:
    """The image's size in the segmenter's model frame, each side at least one pixel (a 1 x 300
    strip would otherwise round its short side to 0)."""
    nh, nw = get_preprocess_shape(h, w, size)
    return max(nh, 1), max(nw, 1)


def resize_longest_side(image: np.ndarray, long_side: int = 1024) -> np.ndarray:
    """Resize an ``HxWx3`` uint8 image with PIL's (antialiased) bilinear filter.

    PIL's filter, not OpenCV's or torch's, because the released EdgeSAM
    predictor uses it; the others move every output.
    """
    new_h, new_w = model_input_hw(image.shape[0], image.shape[1], long_side)
    if (new_h, new_w) == image.shape[:2]:
        return image.copy()
    return np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.Resampling.BILINEAR))


def resize_longest_tensor(image: torch.Tensor, size: int) -> torch.Tensor:
    """``(1, 3, H, W)`` -> ``(1, 3, nh, nw)``, longest side ``size`` (the segmenter's model frame;
    ``(nh, nw)`` is :func:`model_input_hw`, so no side is 0 pixels).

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


def apply_coords(coords: np.ndarray, original_size: tuple[int, int], long_side: int = 1024) -> np.ndarray:
    """Map ``(..., 2)`` original-frame ``(x, y)`` to the model frame (float64)."""
    old_h, old_w = original_size
    new_h, new_w = model_input_hw(old_h, old_w, long_side)
    out = np.array(coords, dtype=np.float64, copy=True)
    out[..., 0] = out[..., 0] * (new_w / old_w)
    out[..., 1] = out[..., 1] * (new_h / old_h)
    return out


def apply_boxes(boxes: np.ndarray, original_size: tuple[int, int], long_side: int = 1024) -> np.ndarray:
    """Map ``(K, 4)`` XYXY boxes from the original to the model frame."""
    return apply_coords(np.asarray(boxes, dtype=np.float64).reshape(-1, 2, 2), original_size, long_side).reshape(-1, 4)


def boxes_to_model_frame(boxes: torch.Tensor, image_hw: tuple[int, int], input_hw: tuple[int, int]) -> torch.Tensor:
    """``(K, 4)`` XYXY boxes from the original frame (``image_hw``) to the model frame, where the
    image is resized to ``input_hw`` (the tensor counterpart of :func:`apply_boxes`; traceable)."""
    (h, w), (nh, nw) = image_hw, input_hw
    scale = torch.tensor([nw / w, nh / h, nw / w, nh / h], device=boxes.device, dtype=boxes.dtype)
    return boxes * scale


def postprocess_masks(low_res: torch.Tensor, input_size: tuple[int, int], original_size: tuple[int, int],
                      img_size: int = 1024) -> torch.Tensor:
    """``(B, C, 256, 256)`` logits -> ``(B, C, H, W)`` logits in the original frame.

    Bilinear up to ``img_size``, crop the un-padded ``input_size`` region,
    bilinear to ``original_size`` (no antialiasing, as the reference does).
    """
    masks = F.interpolate(low_res, (img_size, img_size), mode="bilinear", align_corners=False)
    masks = masks[..., : input_size[0], : input_size[1]]
    return F.interpolate(masks, tuple(original_size), mode="bilinear", align_corners=False)


__all__ = ["get_preprocess_shape", "model_input_hw", "resize_longest_side", "resize_longest_tensor",
           "apply_coords", "apply_boxes", "postprocess_masks"]
