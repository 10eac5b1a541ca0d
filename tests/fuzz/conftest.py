"""Tiny random-weight models shared by the fuzz tests (single-threaded, built once)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ..threads import single_thread


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    with single_thread():
        yield


@pytest.fixture(scope="module")
def tiny_pipes():
    """Two pipelines (points 0 and 2) on a 64 px EdgeSAM and a YOLOv8n at 64 px, random weights."""
    from crackess.detect import YOLOv8
    from crackess.pipeline import Pipeline
    from crackess.segment import EdgeSAM

    torch.manual_seed(0)
    seg, det = EdgeSAM(img_size=64).eval(), YOLOv8(scale="n", nc=1).eval()
    # the paper's per-box layout with a whole-frame detector, and native-scale tiles (256 px) with
    # sliced detection (128 px tiles)
    return [Pipeline(seg, det, points=0, max_boxes=4, det_imgsz=64, max_downscale=None, det_tile=0),
            Pipeline(seg, det, points=2, max_boxes=4, det_imgsz=64, max_downscale=4.0, det_tile=128)]


@pytest.fixture(scope="module")
def tiny_predictor():
    from crackess.segment import EdgeSAM, SamPredictor

    torch.manual_seed(0)
    pred = SamPredictor(EdgeSAM(img_size=64).eval())
    pred.set_image(np.random.default_rng(0).integers(0, 256, (32, 40, 3), dtype=np.uint8))
    return pred
