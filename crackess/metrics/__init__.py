"""crackess.metrics: pixel metrics, box AP50 and per-crack measurements.

Definitions are in ``docs/metrics.md``.
"""

from .detection import DetMetrics, DetReport, box_iou
from .measure import CrackMeasurement, measure_cracks, measure_labels, skeletonize
from .segmentation import SegMetrics, SegReport, SegScores

__all__ = [
    "SegMetrics",
    "SegReport",
    "SegScores",
    "DetMetrics",
    "DetReport",
    "box_iou",
    "CrackMeasurement",
    "measure_cracks",
    "measure_labels",
    "skeletonize",
]
