"""EdgeSAM segmenter: RepViT image encoder, SAM prompt encoder and mask decoder.

>>> from crackess.segment import EdgeSAM, SamPredictor
>>> model = EdgeSAM.from_checkpoint("edge_sam.pth")   # doctest: +SKIP
>>> pred = SamPredictor(model); pred.set_image(image)  # doctest: +SKIP
>>> masks, iou, low_res = pred.predict(box=np.array([10, 20, 300, 400]))  # doctest: +SKIP
"""

from .edge_sam import EdgeSAM
from .hr_head import HRMaskHead, PointMapPrompt
from .image_encoder import RepViTConfig, RepViTImageEncoder
from .mask_decoder import MaskDecoder
from .predictor import SamPredictor
from .prompt_encoder import PromptEncoder
from .transformer import TwoWayTransformer

__all__ = ["EdgeSAM", "SamPredictor", "HRMaskHead", "PointMapPrompt", "RepViTImageEncoder", "RepViTConfig", "PromptEncoder", "MaskDecoder",
           "TwoWayTransformer"]
