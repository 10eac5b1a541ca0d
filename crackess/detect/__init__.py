"""YOLOv8 crack detector: model, safe checkpoint loading, letterbox, NMS, loss.

Typical use (boxes in original-image pixels)::

    from crackess.detect import YOLOv8, YOLOv8Postprocess, letterbox, to_tensor

    model = YOLOv8.from_checkpoint("best.pt")           # eval mode, fp32
    img, lb = letterbox(rgb, model.imgsz, mode="rect")  # rgb: (H, W, 3) uint8
    dets = YOLOv8Postprocess()(model(to_tensor(img))).to_original([lb])
"""

from .letterbox import Letterbox, boxes_to_original, boxes_to_input, letterbox, letterbox_params, to_tensor
from .model import HeadOutput, YOLOv8, make_anchors
from .postprocess import Detections, YOLOv8Postprocess
from .predict import detect_image

__all__ = [
    "YOLOv8",
    "YOLOv8Postprocess",
    "Detections",
    "HeadOutput",
    "Letterbox",
    "letterbox",
    "letterbox_params",
    "to_tensor",
    "boxes_to_original",
    "boxes_to_input",
    "make_anchors",
    "detect_image",
]
