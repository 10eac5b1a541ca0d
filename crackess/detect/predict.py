"""One call from an RGB image to boxes in its own pixels."""

from __future__ import annotations

import numpy as np
import torch

from .letterbox import letterbox, to_tensor
from .model import YOLOv8
from .postprocess import Detections, YOLOv8Postprocess


@torch.inference_mode()
def detect_image(model: YOLOv8, image: np.ndarray, post: YOLOv8Postprocess | None = None,
                 imgsz: int | None = None, mode: str = "rect") -> Detections:
    """Letterbox, forward, NMS and scale back, like upstream's ``predict``.

    ``image`` is ``(H, W, 3)`` uint8 **RGB**. Returns :class:`Detections` for a
    batch of one, in original-image pixels (clipped to the image).
    """
    post = post or YOLOv8Postprocess()
    img, lb = letterbox(image, imgsz or model.imgsz, mode=mode)
    was_training = model.training
    model.eval()
    try:
        raw = model(to_tensor(img).to(next(model.parameters()).device))
    finally:
        model.train(was_training)
    return post(raw.float().cpu()).to_original([lb])


__all__ = ["detect_image"]
