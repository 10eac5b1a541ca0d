"""Pixel metrics of binary crack masks: precision, recall, IoU and Dice.

A prediction is binarized at ``threshold`` (0.5 as in the paper): a pixel is
crack when ``prob > threshold``, the same as SAM's ``logits > 0``. Bool and
integer predictions are used as they are (nonzero = crack). With
``TP, FP, FN`` the pixel counts against the ground truth::

    precision = TP / (TP + FP)      recall = TP / (TP + FN)
    IoU       = TP / (TP + FP + FN) Dice   = 2 TP / (2 TP + FP + FN)

Two ways to summarise a dataset, both always reported:

- **per-image mean**: each metric computed on each image, then averaged
  (every image counts the same, however much crack it holds);
- **pooled** (dataset-level): ``TP, FP, FN`` summed over all images first,
  then the ratios (every crack pixel counts the same, so large cracks weigh
  more).

Empty masks. A ratio is 0/0 only when a mask is empty:

- ground truth **and** prediction empty: a correct "no crack"; all four
  metrics are 1;
- exactly one of them empty: a total miss or a pure false alarm; all four
  metrics are 0 (including the 0/0 one: precision with an empty prediction,
  recall with an empty ground truth).

So every image contributes to every per-image mean, and the pooled figures
follow the same rule when the whole dataset is empty. ``n_empty_gt`` and
``n_empty_pred`` in the report say how many images hit these cases.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class SegScores:
    """Precision, recall, IoU and Dice, each in [0, 1]."""

    precision: float
    recall: float
    iou: float
    dice: float


@dataclass(frozen=True)
class SegReport:
    """What :meth:`SegMetrics.compute` returns.

    Attributes:
        per_image: mean over images of each image's scores.
        pooled: scores of the summed pixel counts.
        n_images: images seen.
        tp, fp, fn: summed pixel counts.
        n_empty_gt, n_empty_pred: images whose ground truth / prediction is empty.
        threshold: the binarization threshold used.
    """

    per_image: SegScores
    pooled: SegScores
    n_images: int
    tp: int
    fp: int
    fn: int
    n_empty_gt: int
    n_empty_pred: int
    threshold: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def scores_from_counts(tp: np.ndarray, fp: np.ndarray, fn: np.ndarray) -> np.ndarray:
    """``(..., 4)`` float64 precision, recall, IoU, Dice from pixel counts (empty rules above)."""
    tp, fp, fn = (np.asarray(v, np.float64) for v in (tp, fp, fn))
    gt_empty = (tp + fn) == 0
    pred_empty = (tp + fp) == 0
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.stack([tp / (tp + fp), tp / (tp + fn), tp / (tp + fp + fn), 2 * tp / (2 * tp + fp + fn)],
                       axis=-1)
    both = (gt_empty & pred_empty)[..., None]
    one = (gt_empty ^ pred_empty)[..., None]
    out = np.where(both, 1.0, np.where(one, 0.0, out))
    return out


def _to_numpy(a: Any, name: str) -> np.ndarray:
    try:
        import torch  # torch only for tensor inputs: the metrics run on NumPy arrays without it

        if isinstance(a, torch.Tensor):
            return a.detach().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(a, np.ndarray):
        return a
    raise InputError(f"{name} must be a numpy array or torch tensor, got {type(a).__name__}")


def _as_batch(a: np.ndarray, name: str) -> np.ndarray:
    """(H, W), (B, H, W) or (B, 1, H, W) -> (B, H, W)."""
    if a.ndim == 2:
        return a[None]
    if a.ndim == 3:
        return a
    if a.ndim == 4 and a.shape[1] == 1:
        return a[:, 0]
    raise InputError(f"{name} must be (H, W), (B, H, W) or (B, 1, H, W), got shape {tuple(a.shape)}")


def binarize(pred: Any, threshold: float = 0.5, name: str = "pred") -> np.ndarray:
    """``pred`` as a bool array: floats ``> threshold``, others nonzero.

    Raises:
        InputError: NaN in a float prediction, or an unsupported dtype.
    """
    p = _to_numpy(pred, name)
    if p.dtype == bool:
        return p
    if p.dtype.kind in "iu":
        return p != 0
    if p.dtype.kind == "f":
        if np.isnan(p).any():
            raise InputError(f"{name} contains NaN")
        return p > threshold
    raise InputError(f"{name} has unsupported dtype {p.dtype}")


def confusion_counts(pred: Any, gt: Any, threshold: float = 0.5) -> np.ndarray:
    """Per-image ``(B, 3)`` int64 ``TP, FP, FN``.

    Args:
        pred: ``(H, W)``, ``(B, H, W)`` or ``(B, 1, H, W)`` probabilities,
            bool or integer mask (numpy or torch).
        gt: same shape, bool/integer (nonzero = crack) or float 0/1.
    """
    p = _as_batch(binarize(pred, threshold, "pred"), "pred")
    g = _as_batch(binarize(gt, 0.5, "gt"), "gt")
    if p.shape != g.shape:
        raise InputError(f"pred shape {tuple(p.shape)} and gt shape {tuple(g.shape)} differ")
    if p.size == 0:
        raise InputError(f"empty masks, shape {tuple(p.shape)}")
    b = p.shape[0]
    p2, g2 = p.reshape(b, -1), g.reshape(b, -1)
    tp = np.count_nonzero(p2 & g2, axis=1)
    fp = np.count_nonzero(p2 & ~g2, axis=1)
    fn = np.count_nonzero(~p2 & g2, axis=1)
    return np.stack([tp, fp, fn], axis=1).astype(np.int64)


class SegMetrics:
    """Accumulates per-image pixel counts; :meth:`compute` gives both summaries.

    ``m.update(pred, gt)`` takes one image or a batch (shapes as
    :func:`confusion_counts`); images of different sizes may go in separate
    calls. For distributed evaluation gather :attr:`counts` from every rank
    and :meth:`merge` them.
    """

    def __init__(self, threshold: float = 0.5):
        if not 0.0 <= float(threshold) < 1.0:
            raise InputError(f"threshold must be in [0, 1), got {threshold!r}")
        self.threshold = float(threshold)
        self._counts: list[np.ndarray] = []

    def reset(self) -> None:
        self._counts = []

    def update(self, pred: Any, gt: Any) -> np.ndarray:
        """Add images; returns their ``(B, 4)`` per-image scores."""
        c = confusion_counts(pred, gt, self.threshold)
        self._counts.append(c)
        return scores_from_counts(c[:, 0], c[:, 1], c[:, 2])

    @property
    def counts(self) -> np.ndarray:
        """``(N, 3)`` int64 ``TP, FP, FN`` of every image so far, in order."""
        return np.concatenate(self._counts) if self._counts else np.zeros((0, 3), np.int64)

    def merge(self, other: "SegMetrics | np.ndarray") -> None:
        """Append another accumulator's (or a ``(N, 3)`` array's) images."""
        c = other.counts if isinstance(other, SegMetrics) else np.asarray(other)
        if c.ndim != 2 or c.shape[1] != 3:
            raise InputError(f"counts must be (N, 3), got shape {tuple(c.shape)}")
        self._counts.append(c.astype(np.int64))

    def __len__(self) -> int:
        return int(sum(len(c) for c in self._counts))

    def per_image(self) -> np.ndarray:
        """``(N, 4)`` float64 precision, recall, IoU, Dice of every image."""
        c = self.counts
        return scores_from_counts(c[:, 0], c[:, 1], c[:, 2])

    def compute(self) -> SegReport:
        """Both summaries. Raises :class:`InputError` if no image was added."""
        c = self.counts
        if len(c) == 0:
            raise InputError("SegMetrics.compute() called before any update()")
        per = scores_from_counts(c[:, 0], c[:, 1], c[:, 2]).mean(axis=0)
        tp, fp, fn = (int(v) for v in c.sum(axis=0))
        pooled = scores_from_counts(np.array(tp), np.array(fp), np.array(fn))
        return SegReport(
            per_image=SegScores(*(float(v) for v in per)),
            pooled=SegScores(*(float(v) for v in pooled)),
            n_images=len(c),
            tp=tp,
            fp=fp,
            fn=fn,
            n_empty_gt=int(((c[:, 0] + c[:, 2]) == 0).sum()),
            n_empty_pred=int(((c[:, 0] + c[:, 1]) == 0).sum()),
            threshold=self.threshold,
        )


__all__ = ["SegScores", "SegReport", "SegMetrics", "binarize", "confusion_counts", "scores_from_counts"]
