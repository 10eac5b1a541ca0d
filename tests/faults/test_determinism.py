"""Same input, bitwise-equal masks: across runs, across fresh model loads, and across batch sizes 1 and 8 (CPU)."""

from __future__ import annotations

import numpy as np
import torch

from crackess.data.io import read_image
from crackess.pipeline import Pipeline

from ..threads import single_thread


def test_bitwise_equal_across_runs_and_batch_sizes(frames, weights):
    folder, keys = frames
    imgs = [read_image(folder / k) for k in keys["good"]] * 2  # 12 images, batches of 8 and 1 compared below
    imgs = imgs[:8]
    with single_thread():
        for points in (2,):
            a = Pipeline.from_checkpoints(weights["segmenter"], weights["detector"], points=points, max_boxes=2)
            b = Pipeline.from_checkpoints(weights["segmenter"], weights["detector"], points=points, max_boxes=2)
            one = [a(im).mask for im in imgs]
            eight = [r.mask for r in a(imgs)]
            fresh = [r.mask for r in b(imgs)]
            for x, y, z in zip(one, eight, fresh):
                assert x.dtype == bool and np.array_equal(x, y) and np.array_equal(x, z)
            boxed = [a(im, boxes=[[2, 3, 60, 40]]).mask for im in imgs]
            boxed8 = [r.mask for r in a(imgs, boxes=[[[2, 3, 60, 40]]] * 8)]
            assert all(np.array_equal(x, y) for x, y in zip(boxed, boxed8))
