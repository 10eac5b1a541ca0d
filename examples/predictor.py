"""Prompt EdgeSAM with boxes and points on one image.

    python examples/predictor.py edge_sam.pth image.jpg 100 80 400 360
"""

import sys

import numpy as np

from crackess.data.io import read_image, write_png_atomic
from crackess.segment import EdgeSAM, SamPredictor

ckpt, path, *box = sys.argv[1:]
model = EdgeSAM.from_checkpoint(ckpt)
pred = SamPredictor(model)
pred.set_image(read_image(path))                   # the encoder runs once
masks, iou, _ = pred.predict(box=np.array(box, dtype=float), multimask_output=False)
print(f"mask covers {int(masks[0].sum())} pixels, predicted IoU {iou[0]:.3f}")
write_png_atomic("mask.png", masks[0])
