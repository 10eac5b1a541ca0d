"""What the pipeline returns: a typed result per image, with per-crack measurements."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import cv2
import numpy as np

from .._files import to_json
from ..data.boxes import label_cracks
from ..errors import ImageError
from ..metrics.measure import CrackMeasurement, measure_labels


@dataclass(frozen=True)
class Crack(CrackMeasurement):
    """One crack instance of the final mask (original-image pixels): every field of
    :class:`~crackess.metrics.CrackMeasurement` (lengths and widths in pixels, the ``*_mm``
    fields when ``mm_per_px`` was given; definitions in ``docs/metrics.md``), plus its pixels.

    ``mask`` is the instance's pixels inside ``bbox_xyxy`` (exclusive right and bottom edges),
    as a bool array of the box's size.
    """

    mask: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool), repr=False, compare=False)

    @classmethod
    def from_measurement(cls, meas: CrackMeasurement, mask: np.ndarray) -> "Crack":
        return cls(**{f.name: getattr(meas, f.name) for f in fields(CrackMeasurement)}, mask=mask)

    def to_dict(self) -> dict[str, Any]:
        """The measurements as JSON-ready values (the mask is left out)."""
        d = {f.name: getattr(self, f.name) for f in fields(CrackMeasurement)}
        d["bbox_xyxy"] = [float(v) for v in self.bbox_xyxy]
        return d


@dataclass
class CrackResult:
    """The pipeline's output for one image. Every coordinate is in original-image pixels.

    Attributes:
        mask: ``(H, W)`` bool, the final (refined) crack mask.
        initial_mask: ``(H, W)`` bool, the segmentation before CMRM.
        boxes: ``(K, 4)`` float32 XYXY box prompts (detector or given).
        scores: ``(K,)`` detector scores (1.0 for given boxes).
        points: ``(R, P, 2)`` CMRM point prompts ``(x, y)``, one row per refined region: a
            box in the paper's layout (``R = K``), a segmenter tile in the native-scale layout
            (``Pipeline(max_downscale=...)``, the default); ``point_labels`` ``(R, P)``: 1
            positive, 0 negative, -1 unused slot.
        cracks: measured crack instances.
        timings: seconds per stage.
        mask_scores: ``(K,)`` float32, each kept box's mask-quality score (empty when no score
            ran: caller boxes, or a pipeline without a mask-score head).
        dropped_boxes: ``(D, 4)`` float32 XYXY, the detector boxes whose masks scored below
            ``min_mask_score`` and were dropped (``boxes`` holds the kept ones).
    """

    mask: np.ndarray
    initial_mask: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray
    points: np.ndarray
    point_labels: np.ndarray
    cracks: list[Crack] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    mm_per_px: float | None = None
    mask_scores: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    dropped_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float32))

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(self.mask.shape)

    @property
    def num_cracks(self) -> int:
        return len(self.cracks)

    def overlay(self, image: np.ndarray, alpha: float = 0.5, color: tuple[int, int, int] = (255, 40, 40),
                boxes: bool = True) -> np.ndarray:
        """``(H, W, 3)`` uint8: the image blended with the mask (weighted combination), boxes drawn."""
        img = np.asarray(image)
        if img.shape[:2] != self.mask.shape or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ImageError(f"overlay needs the ({self.mask.shape[0]}, {self.mask.shape[1]}, 3) uint8 image the "
                             f"result came from, got {img.shape} {img.dtype}")
        if not 0.0 <= alpha <= 1.0:
            raise ImageError(f"alpha must be in [0, 1], got {alpha}")
        out = img.astype(np.float32)
        col = np.asarray(color, np.float32)
        out[self.mask] = (1 - alpha) * out[self.mask] + alpha * col
        out = np.clip(np.rint(out), 0, 255).astype(np.uint8)
        if boxes:
            t = max(1, round(max(self.mask.shape) / 800))
            for b in self.boxes:
                x0, y0, x1, y1 = (int(round(v)) for v in b)
                cv2.rectangle(out, (x0, y0), (x1, y1), (255, 210, 0), t)
            for pts, labs in zip(self.points, self.point_labels):
                for (x, y), lab in zip(pts, labs):
                    if lab >= 0:
                        cv2.circle(out, (int(round(x)), int(round(y))), 3 * t, (0, 220, 0) if lab == 1 else (220, 0, 0), -1)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "image_size": list(self.image_size),
            "crack_pixels": int(self.mask.sum()),
            "mm_per_px": self.mm_per_px,
            "boxes": self.boxes.round(2).tolist(),
            "scores": [round(float(s), 4) for s in self.scores],
            "mask_scores": [round(float(s), 4) for s in self.mask_scores],
            "dropped_boxes": self.dropped_boxes.round(2).tolist(),
            "points": self.points.round(2).tolist(),
            "point_labels": self.point_labels.tolist(),
            "cracks": [c.to_dict() for c in self.cracks],
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
        }

    def to_json(self, indent: int | None = 1) -> str:
        return to_json(self.to_dict(), indent=indent)


def measure_mask(mask: np.ndarray, mm_per_px: float | None = None, min_area: int = 16,
                 merge_gap: int = 0) -> list[Crack]:
    """Split an ``(H, W)`` bool crack mask into instances and measure each (``docs/metrics.md``)."""
    labels, n = label_cracks(mask, merge_gap=merge_gap, min_area=min_area)
    out = []
    for meas in measure_labels(labels, n, mm_per_px=mm_per_px):
        x0, y0, x1, y1 = (int(round(v)) for v in meas.bbox_xyxy)
        inst = labels[y0:y1, x0:x1] == meas.index
        out.append(Crack.from_measurement(meas, inst))
    return out


__all__ = ["Crack", "CrackResult", "measure_mask"]
