"""Box AP at IoU 0.5 and recall, for crack detectors.

Matching (per image, per class, COCO style): predictions are taken in order
of falling score (ties keep their input order); each is matched to the
still-unmatched ground-truth box of the same class with the highest IoU, if
that IoU is ``>= iou_threshold``. A match is a true positive; an unmatched
prediction is a false positive.

AP (per class): all predictions of the class over the dataset are sorted by
score; cumulative TP/FP give a precision-recall curve. The precision envelope
(``p_interp(r) = max precision at recall >= r``) is sampled at the **101
recall points** ``0, 0.01, ..., 1`` and averaged (the COCO rule; a point above
the largest recall reached counts 0). Ultralytics' validator integrates the
same envelope with the trapezoid rule instead, so its AP50 can differ from
ours in the second decimal.

AP50 is the mean over classes that have at least one ground-truth box. Recall
is ``TP / n_gt`` using every prediction given (so it depends on the score
threshold the caller applied), pooled over classes. With no ground-truth box
at all, AP50 and recall are NaN.

Boxes are ``(K, 4)`` xyxy in any one pixel frame shared by predictions and
ground truth; IoU uses continuous coordinates (area ``(x1-x0) * (y1-y0)``),
matching :mod:`crackess.data.boxes`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..data.boxes import as_boxes, label_cracks
from ..errors import InputError


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(K, M)`` float64 IoU of ``(K, 4)`` and ``(M, 4)`` xyxy boxes (0 where both areas are 0)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = iw * ih
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def _np(a: Any) -> np.ndarray:
    try:
        import torch  # torch only for tensor inputs: the metrics run on NumPy arrays without it

        if isinstance(a, torch.Tensor):
            return a.detach().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    return np.asarray(a)


def _boxes(a: Any, name: str) -> np.ndarray:
    # float64: IoUs near the 0.5 threshold must not flip on rounding.
    return as_boxes(a, name, np.float64)


def _vector(a: Any, n: int, name: str, default: float | None = None, kind: str = "f") -> np.ndarray:
    if a is None:
        if default is None:
            raise InputError(f"{name} is required")
        return np.full(n, default, np.float64 if kind == "f" else np.int64)
    arr = _np(a)
    if arr.dtype.kind not in "iuf":
        raise InputError(f"{name} must be numeric, got dtype {arr.dtype}")
    v = arr.reshape(-1)
    if v.shape != (n,):
        raise InputError(f"{name} must have shape ({n},), got {tuple(arr.shape)}")
    if kind == "f":
        v = v.astype(np.float64)
        if not np.isfinite(v).all():
            raise InputError(f"{name} contain NaN or Inf")
        return v
    if v.dtype.kind not in "iu" and not (v.dtype.kind == "f" and np.all(v == np.round(v))):
        raise InputError(f"{name} must be integer class ids, got dtype {v.dtype}")
    return v.astype(np.int64)


def match_image(pred_boxes: np.ndarray, pred_scores: np.ndarray, pred_labels: np.ndarray, gt_boxes: np.ndarray,
                gt_labels: np.ndarray, iou_threshold: float) -> np.ndarray:
    """``(K,)`` bool: which predictions of one image are true positives (rule above)."""
    tp = np.zeros(len(pred_boxes), bool)
    if len(pred_boxes) == 0 or len(gt_boxes) == 0:
        return tp
    iou = box_iou(pred_boxes, gt_boxes)
    iou[pred_labels[:, None] != gt_labels[None, :]] = -1.0
    taken = np.zeros(len(gt_boxes), bool)
    for i in np.argsort(-pred_scores, kind="stable"):
        row = np.where(taken, -1.0, iou[i])
        j = int(np.argmax(row))
        if row[j] >= iou_threshold:
            tp[i] = True
            taken[j] = True
    return tp


def average_precision_101(tp_sorted: np.ndarray, n_gt: int) -> float:
    """COCO 101-point AP from a score-sorted ``(K,)`` bool TP vector."""
    if n_gt <= 0:
        return float("nan")
    if len(tp_sorted) == 0:
        return 0.0
    ctp = np.cumsum(tp_sorted)
    cfp = np.cumsum(~tp_sorted)
    recall = ctp / n_gt
    precision = ctp / (ctp + cfp)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    points = np.linspace(0.0, 1.0, 101)
    idx = np.searchsorted(recall, points, side="left")
    sampled = np.where(idx < len(envelope), envelope[np.minimum(idx, len(envelope) - 1)], 0.0)
    return float(sampled.mean())


@dataclass(frozen=True)
class DetReport:
    """What :meth:`DetMetrics.compute` returns.

    Attributes:
        ap50: mean over classes with ground truth of the 101-point AP at IoU ``iou_threshold``.
        recall: TP / n_gt over all predictions given, pooled over classes.
        precision: TP / n_pred over all predictions given (NaN with no prediction).
        ap_per_class: class id -> AP.
        n_images, n_gt, n_pred, tp: counts.
        iou_threshold: the IoU threshold used.
    """

    ap50: float
    recall: float
    precision: float
    n_images: int
    n_gt: int
    n_pred: int
    tp: int
    iou_threshold: float
    ap_per_class: dict[int, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class DetMetrics:
    """Accumulates detections image by image; :meth:`compute` gives AP50 and recall."""

    def __init__(self, iou_threshold: float = 0.5):
        if not 0.0 < float(iou_threshold) <= 1.0:
            raise InputError(f"iou_threshold must be in (0, 1], got {iou_threshold!r}")
        self.iou_threshold = float(iou_threshold)
        self.reset()

    def reset(self) -> None:
        self._scores: list[np.ndarray] = []
        self._labels: list[np.ndarray] = []
        self._tp: list[np.ndarray] = []
        self._gt_labels: list[np.ndarray] = []
        self.n_images = 0

    def update(self, pred_boxes: Any, pred_scores: Any, gt_boxes: Any, pred_labels: Any = None,
               gt_labels: Any = None) -> None:
        """Add one image.

        Args:
            pred_boxes: ``(K, 4)`` xyxy; pred_scores: ``(K,)``.
            gt_boxes: ``(M, 4)`` xyxy in the same frame.
            pred_labels, gt_labels: ``(K,)`` / ``(M,)`` integer class ids; all 0 when omitted.
        """
        pb = _boxes(pred_boxes, "pred_boxes")
        gb = _boxes(gt_boxes, "gt_boxes")
        ps = _vector(pred_scores, len(pb), "pred_scores")
        pl = _vector(pred_labels, len(pb), "pred_labels", 0, "i")
        gl = _vector(gt_labels, len(gb), "gt_labels", 0, "i")
        self._tp.append(match_image(pb, ps, pl, gb, gl, self.iou_threshold))
        self._scores.append(ps)
        self._labels.append(pl)
        self._gt_labels.append(gl)
        self.n_images += 1

    def compute(self) -> DetReport:
        if self.n_images == 0:
            raise InputError("DetMetrics.compute() called before any update()")
        scores = np.concatenate(self._scores)
        labels = np.concatenate(self._labels)
        tp = np.concatenate(self._tp)
        gt_labels = np.concatenate(self._gt_labels)
        classes = np.unique(gt_labels)
        ap = {}
        for c in classes:
            sel = labels == c
            order = np.argsort(-scores[sel], kind="stable")
            ap[int(c)] = average_precision_101(tp[sel][order], int((gt_labels == c).sum()))
        n_gt, n_pred, n_tp = len(gt_labels), len(scores), int(tp.sum())
        return DetReport(
            ap50=float(np.mean(list(ap.values()))) if ap else float("nan"),
            recall=n_tp / n_gt if n_gt else float("nan"),
            precision=n_tp / n_pred if n_pred else float("nan"),
            n_images=self.n_images,
            n_gt=n_gt,
            n_pred=n_pred,
            tp=n_tp,
            iou_threshold=self.iou_threshold,
            ap_per_class=ap,
        )


@dataclass
class BoxStats:
    """How a detector's boxes sit on the cracks of full frames, pooled over images.

    Per image the ground-truth cracks are the mask's components by the crack rule
    (:func:`crackess.data.boxes.label_cracks`). A crack is *boxed* when the union of the
    predicted boxes covers at least ``cover`` of its pixels. A box is *on a crack* when it holds
    a crack pixel, else it is a *false box*. ``compute()`` gives:

    - ``box_recall``: boxed cracks / cracks;
    - ``boxes_per_crack``: boxes on a crack / boxed cracks (1 is one box per crack);
    - ``false_boxes``: boxes on no crack, and ``false_box_share`` of all boxes;
    - ``free_frames`` and ``free_frames_with_boxes``: frames without a crack, and how many got
      any box. Boxes are xyxy in mask pixels.
    """

    cover: float = 0.5
    cracks: int = 0
    boxed: int = 0
    boxes: int = 0
    on_crack: int = 0
    free_frames: int = 0
    free_frames_with_boxes: int = 0

    def update(self, boxes: Any, gt: Any) -> None:
        g = np.asarray(gt, bool)
        if g.ndim != 2:
            raise InputError(f"gt must be an (H, W) mask, got shape {g.shape}")
        b = _boxes(boxes, "boxes")
        h, w = g.shape
        covered = np.zeros((h, w), bool)
        hits = 0
        for x0, y0, x1, y1 in b:
            xa, ya = max(int(np.floor(x0)), 0), max(int(np.floor(y0)), 0)
            xb, yb = min(int(np.ceil(x1)), w), min(int(np.ceil(y1)), h)
            if xb <= xa or yb <= ya:
                continue
            covered[ya:yb, xa:xb] = True
            hits += bool(g[ya:yb, xa:xb].any())
        labels, n = label_cracks(g)
        self.boxes += len(b)
        self.on_crack += hits
        if n == 0:
            self.free_frames += 1
            self.free_frames_with_boxes += int(len(b) > 0)
            return
        area = np.bincount(labels.ravel(), minlength=n + 1)[1:]
        inside = np.bincount(labels[covered].ravel(), minlength=n + 1)[1:]
        self.cracks += n
        self.boxed += int((inside >= self.cover * np.maximum(area, 1)).sum())

    def compute(self) -> dict[str, float]:
        nan = float("nan")
        return {"box_recall": self.boxed / self.cracks if self.cracks else nan,
                "boxes_per_crack": self.on_crack / self.boxed if self.boxed else nan,
                "false_boxes": float(self.boxes - self.on_crack),
                "false_box_share": (self.boxes - self.on_crack) / self.boxes if self.boxes else nan,
                "gt_cracks": float(self.cracks), "free_frames": float(self.free_frames),
                "free_frames_with_boxes": float(self.free_frames_with_boxes)}


__all__ = ["box_iou", "match_image", "average_precision_101", "DetReport", "DetMetrics", "BoxStats"]
