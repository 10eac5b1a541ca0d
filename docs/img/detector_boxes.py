"""Makes ``detector_boxes.png``: crack boxes derived from masks, as the detector is trained.

Run from the repository root: ``python docs/img/detector_boxes.py``. It reads
``uav_crack_kaggle`` (CC0) from ``../shared/data`` (or ``$CRACKESS_DATA``).
Left of each pair: mask in red with one thin grey box per 8-connected
component; right: the training boxes after merging fragments (green).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from crackess.data.boxes import mask_to_boxes
from crackess.data.io import read_image, read_mask

STEMS = ["slide1211", "slide607"]
HERE = Path(__file__).resolve().parent


def _panel(image: np.ndarray, mask: np.ndarray, boxes: np.ndarray, colour, title: str) -> np.ndarray:
    out = image.copy()
    out[mask] = (0.45 * out[mask] + 0.55 * np.array([255, 40, 40])).astype(np.uint8)
    for x0, y0, x1, y1 in boxes.round().astype(int):
        cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), colour, 2)
    cv2.rectangle(out, (0, 0), (out.shape[1], 26), (0, 0, 0), -1)
    cv2.putText(out, title, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def main() -> None:
    env = os.environ.get("CRACKESS_DATA")
    root = (Path(env) if env else HERE.parents[2] / "shared" / "data") / "uav_crack_kaggle"
    rows = []
    for stem in STEMS:
        image = read_image(root / "images" / f"{stem}.jpg")
        mask = read_mask(root / "masks" / f"{stem}.png")
        parts = mask_to_boxes(mask, merge_gap=0)
        cracks = mask_to_boxes(mask)
        gap = np.full((image.shape[0], 8, 3), 255, np.uint8)
        rows.append(np.hstack([_panel(image, mask, parts, (200, 200, 200), f"{len(parts)} components"), gap,
                               _panel(image, mask, cracks, (40, 220, 40), f"{len(cracks)} training boxes")]))
    sep = np.full((8, rows[0].shape[1], 3), 255, np.uint8)
    fig = np.vstack([rows[0], sep, rows[1]])
    fig = cv2.resize(fig, (fig.shape[1] * 3 // 4, fig.shape[0] * 3 // 4), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(HERE / "detector_boxes.png"), cv2.cvtColor(fig, cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_PNG_COMPRESSION, 9])


if __name__ == "__main__":
    main()
