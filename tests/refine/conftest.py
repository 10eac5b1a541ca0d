from __future__ import annotations

import cv2
import numpy as np
import pytest

SIZE = 128


def perturb(m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A plausible re-segmentation M' of M: grown or shrunk, shifted, with blobs added or cut."""
    s = m.shape[0]
    out = m.astype(np.uint8).copy()
    k = int(rng.integers(1, 4)) * 2 + 1
    out = cv2.dilate(out, np.ones((k, k), np.uint8)) if rng.random() < 0.5 else cv2.erode(out, np.ones((3, 3), np.uint8))
    dx, dy = (int(v) for v in rng.integers(-4, 5, 2))
    out = np.roll(out, (dy, dx), (0, 1))
    for _ in range(int(rng.integers(0, 4))):
        c = rng.integers(0, s, 2)
        cv2.circle(out, (int(c[0]), int(c[1])), int(rng.integers(4, s // 8)), int(rng.integers(0, 2)), -1)
    return out > 0


@pytest.fixture(scope="session")
def mask_pairs(data_dir):
    """(M, M', kernel index) triples from real crack masks of every set, at SIZE x SIZE."""
    rng = np.random.default_rng(0)
    files = []
    for ds in sorted(p for p in data_dir.iterdir() if (p / "masks").is_dir()):
        files += sorted((ds / "masks").glob("*.png"))[:6]
    out = []
    for f in files:
        gt = cv2.resize(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), (SIZE, SIZE)) > 127
        m = cv2.dilate(gt.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        out.append((m, perturb(m, rng), int(rng.integers(0, 8))))
    return out
