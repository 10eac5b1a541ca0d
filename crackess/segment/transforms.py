"""Resizing between the original image frame and the 1024 model frame.

* original frame: pixels of the caller's image, ``(x, y)`` = (column, row).
* model frame: pixels of the image resized so its longest side is 1024 and
  zero-padded at the bottom and right to 1024x1024.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image


def get_preprocess_shape(h: int, w: int, long_side: int = 1024) -> tuple[int, int]:
    """``(new_h, new_w)`` with the longest side ``long_side``, rounded half up."""
    scale = long_side * 1.0 / max(h, w)
    return int(h * scale + 0.5), int(w * scale + 0.5)


def resize_longest_side(image: np.ndarray, long_side: int = 1024) -> np.ndarray:
    """Resize an ``HxWx3`` uint8 image with PIL's (antialiased) bilinear filter.

    PIL's filter, not OpenCV's or torch's, because the released EdgeSAM
    predictor uses it; the others move every output.
    """
    new_h, new_w = get_preprocess_shape(image.shape[0], image.shape[1], long_side)
    if (new_h, new_w) == image.shape[:2]:
        return image.copy()
    return np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.Resampling.BILINEAR))


def apply_coords(coords: np.ndarray, original_size: tuple[int, int], long_side: int = 1024) -> np.ndarray:
    """Map ``(..., 2)`` original-frame ``(x, y)`` to the model frame (float64)."""
    old_h, old_w = original_size
    new_h, new_w = get_preprocess_shape(old_h, old_w, long_side)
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


__all__ = ["get_preprocess_shape", "resize_longest_side", "apply_coords", "apply_boxes", "postprocess_masks"]
