from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from ..conftest import DATA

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


def synthetic_cracks(count: int, rng: np.random.Generator, size: int = SIZE) -> list[np.ndarray]:
    """Crack-like masks: random walks 1-6 px wide with bends and a branch or two, some crossing
    themselves (holes), some touching the border."""
    out = []
    for _ in range(count):
        img = np.zeros((size, size), np.uint8)
        for _ in range(int(rng.integers(1, 4))):
            p = rng.uniform(0, size, 2)
            angle = rng.uniform(0, 2 * np.pi)
            width = int(rng.integers(1, 7))
            for _ in range(int(rng.integers(8, 30))):
                angle += rng.normal(0, 0.5)
                q = np.clip(p + rng.uniform(3, 12) * np.array([np.cos(angle), np.sin(angle)]), 0, size - 1)
                cv2.line(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), 1, width)
                p = q
        out.append(img > 0)
    return out


@pytest.fixture(scope="session")
def mask_pairs():
    """(M, M', kernel index) triples at SIZE x SIZE: real crack masks of every set in the shared data
    where it is present (required under ``CRACKESS_REQUIRE_SHARED=1``), and synthetic cracks always,
    so the engine agreement tests run on a machine without the data too."""
    rng = np.random.default_rng(0)
    files = []
    if DATA.is_dir():
        for ds in sorted(p for p in DATA.iterdir() if (p / "masks").is_dir()):
            files += sorted((ds / "masks").glob("*.png"))[:6]
    elif os.environ.get("CRACKESS_REQUIRE_SHARED") == "1":
        pytest.fail(f"crack datasets not found at {DATA} (set CRACKESS_SHARED)")
    gts = [cv2.resize(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), (SIZE, SIZE)) > 127 for f in files]
    out = []
    for gt in gts + synthetic_cracks(16, np.random.default_rng(1)):
        m = cv2.dilate(gt.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        out.append((m, perturb(m, rng), int(rng.integers(0, 8))))
    return out
