"""A Pipeline stand-in for the inspection tests (no model needed)."""

from __future__ import annotations

import numpy as np

from crackess.pipeline.result import CrackResult, measure_mask


class DarkPipe:
    """The frame's dark pixels are the crack."""

    def __call__(self, img, mm_per_px=None):
        mask = img.mean(2) < 60
        e = np.zeros((0, 4), np.float32)
        return CrackResult(mask, mask.copy(), e, np.zeros(0, np.float32), np.zeros((0, 0, 2), np.float32),
                           np.zeros((0, 0), np.int64), measure_mask(mask, mm_per_px), {}, mm_per_px)
