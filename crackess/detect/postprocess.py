"""Fixed-capacity, export-friendly post-processing of the raw YOLOv8 output.

:class:`YOLOv8Postprocess` turns ``(B, 4+nc, A)`` into :class:`Detections`
with a fixed number ``K = max_det`` of rows per image. It is written as
static-shape tensor code (TopK, GatherElements, MatMul, Where, ArgMax): no
boolean indexing, no NonZero, no data-dependent loop in an exported graph.

Algorithm and why it equals upstream's greedy NMS
--------------------------------------------------
1. Per anchor: best class score and its label; anchors with score ``> conf``
   are candidates (strict, like upstream).
2. The ``C = min(max_candidates, A)`` best candidates are taken with TopK,
   sorted by descending score. Greedy NMS decides a box only from boxes
   with higher scores, so on these ``C`` boxes it gives exactly the first
   survivors of greedy NMS on all boxes.
3. Full IoU matrix; ``S[i, j] = iou > thr`` (strict) for ``i < j`` in the
   same class (class-aware via upstream's ``class × 7680`` coordinate offset).
4. Greedy NMS is the unique solution of ``keep_j = valid_j ∧ ¬∃ i<j: keep_i ∧
   S[i, j]``. Iterating ``keep ← valid ∧ ¬(keep·S > 0)`` from ``keep = valid``
   reaches it; after ``t`` rounds the first ``t`` entries are final, and in
   practice a dozen rounds settle everything. In eager mode we iterate until
   nothing changes (exact). In a traced/exported graph we run ``iters``
   rounds and then keep only the prefix before the first entry that still
   changes: a prefix that is stable under one more round is the exact greedy
   result of that prefix. So the output is never wrong; in pathological
   cases it can only be cut short, and ``truncated`` says so.
5. The survivors, in descending score order, fill the ``K`` output rows;
   unused rows are all zero (score 0, label 0) and ``num`` counts valid rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..errors import InputError
from ..graph import is_exporting
from .box_ops import box_iou
from .letterbox import boxes_to_original

MAX_WH = 7680.0  # upstream's class offset: boxes of different classes never overlap

#: names of the exported graph's inputs and outputs (one place, used by tests and export code)
ONNX_INPUT_NAMES = ("raw",)
ONNX_OUTPUT_NAMES = ("boxes", "scores", "labels", "num", "truncated")


@dataclass
class Detections:
    """Fixed-capacity detections for a batch.

    * ``boxes`` ``(B, K, 4)`` float: x1, y1, x2, y2. Frame: pixels of the
      network input (after letterbox) when produced by :class:`YOLOv8Postprocess`;
      :meth:`to_original` maps them to original-image pixels.
    * ``scores`` ``(B, K)``: class confidence, descending; 0 in unused rows.
    * ``labels`` ``(B, K)`` int64: class ids; 0 in unused rows.
    * ``num`` ``(B,)`` int64: valid rows per image (they come first).
    * ``truncated`` ``(B,)`` bool: True if more boxes would have survived
      than the fixed candidate count / iteration bound allowed (never set on
      ordinary inputs).
    """

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor
    num: torch.Tensor
    truncated: torch.Tensor | None = None
    frame: str = "input"

    @property
    def valid(self) -> torch.Tensor:
        """``(B, K)`` bool mask of the valid rows."""
        k = self.scores.shape[1]
        return torch.arange(k, device=self.num.device)[None] < self.num[:, None]

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def per_image(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Valid ``(boxes (n, 4), scores (n,), labels (n,))`` of image ``i``."""
        n = int(self.num[i])
        return self.boxes[i, :n], self.scores[i, :n], self.labels[i, :n]

    def to_original(self, letterboxes) -> "Detections":
        """Map boxes to original-image pixels with one :class:`Letterbox` per image (clipped)."""
        if not isinstance(letterboxes, (list, tuple)):
            letterboxes = [letterboxes]
        if len(letterboxes) != len(self):
            raise InputError(f"need one Letterbox per image: {len(letterboxes)} for a batch of {len(self)}")
        boxes = torch.stack([boxes_to_original(self.boxes[i], lb) for i, lb in enumerate(letterboxes)])
        boxes = boxes * self.valid[..., None]
        return Detections(boxes, self.scores, self.labels, self.num, self.truncated, frame="original")


class YOLOv8Postprocess(nn.Module):
    """Raw ``(B, 4+nc, A)`` → :class:`Detections` with ``K = max_det`` rows.

    Defaults are upstream's predictor defaults: ``conf=0.25`` (strict ``>``),
    ``iou=0.7`` (suppress when IoU ``>`` it), ``max_det=300``, class-aware,
    one label per anchor. ``max_candidates`` caps the boxes entering NMS
    (upstream: 30000); ``iters`` is the fixed round count used in exported graphs.
    """

    def __init__(self, conf: float = 0.25, iou: float = 0.7, max_det: int = 300, max_candidates: int = 1024,
                 agnostic: bool = False, iters: int = 32):
        super().__init__()
        if not 0.0 <= conf < 1.0:
            raise InputError(f"conf must be in [0, 1), got {conf}")
        if not 0.0 <= iou <= 1.0:
            raise InputError(f"iou must be in [0, 1], got {iou}")
        if max_det < 1 or max_candidates < 1 or iters < 1:
            raise InputError("max_det, max_candidates and iters must be >= 1")
        self.conf, self.iou, self.max_det = float(conf), float(iou), int(max_det)
        self.max_candidates, self.agnostic, self.iters = int(max_candidates), bool(agnostic), int(iters)

    def forward(self, raw: torch.Tensor) -> Detections:
        boxes, scores, labels, num, truncated = self.tensors(raw)
        return Detections(boxes, scores, labels, num, truncated)

    def tensors(self, raw: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The same as :meth:`forward` as a tuple ``(boxes, scores, labels, num, truncated)`` (for export)."""
        tracing = is_exporting()
        if not tracing:
            self._check(raw)
        b, a = raw.shape[0], raw.shape[2]
        c = min(self.max_candidates, int(a))
        k = self.max_det

        cls_scores = raw[:, 4:, :]
        score, label = cls_scores.max(1)  # (B, A)
        above = score > self.conf
        masked = torch.where(above, score, -1.0)
        top_s, top_i = masked.topk(c, dim=1)  # sorted, descending
        valid = top_s > self.conf
        xywh = torch.gather(raw[:, :4, :], 2, top_i[:, None, :].expand(b, 4, c)).transpose(1, 2)
        half = xywh[..., 2:] / 2
        boxes = torch.cat((xywh[..., :2] - half, xywh[..., :2] + half), -1)  # (B, C, 4)
        top_l = torch.gather(label, 1, top_i)

        nms_boxes = boxes if self.agnostic else boxes + (top_l.to(boxes.dtype) * MAX_WH)[..., None]
        iou = box_iou(nms_boxes, nms_boxes)
        # candidate rank 0..C-1, computed from data so an exporter cannot fold a C×C constant into the file
        ar = torch.cumsum(top_i[0] * 0 + 1, 0) - 1
        later = ar[:, None] < ar[None, :]
        pair_valid = valid[:, :, None] & valid[:, None, :]
        sup = ((iou > self.iou) & later[None] & pair_valid).to(boxes.dtype)  # sup[b, i, j]: i suppresses j

        def step(keep: torch.Tensor) -> torch.Tensor:
            hit = torch.matmul(keep.to(boxes.dtype)[:, None, :], sup)[:, 0, :] > 0
            return valid & ~hit

        keep = valid
        if tracing:
            for _ in range(self.iters):
                keep = step(keep)
            nxt = step(keep)
        else:
            for _ in range(c + 1):  # converges in <= c rounds (prefix argument above)
                nxt = step(keep)
                if torch.equal(nxt, keep):
                    break
                keep = nxt
        changed = nxt != keep
        first_changed = torch.where(changed.any(1), changed.to(torch.int64).argmax(1), c)
        stable = ar[None, :] < first_changed[:, None]
        keep = nxt & stable

        final = torch.where(keep, top_s, -1.0)
        kk = min(k, c)
        out_s, out_i = final.topk(kk, dim=1)
        ok = out_s > self.conf
        out_b = torch.gather(boxes, 1, out_i[..., None].expand(b, kk, 4)) * ok[..., None].to(boxes.dtype)
        out_l = torch.gather(top_l, 1, out_i) * ok.to(top_l.dtype)
        out_s = out_s * ok.to(out_s.dtype)
        if kk < k:
            out_b = torch.cat((out_b, out_b.new_zeros(b, k - kk, 4)), 1)
            out_s = torch.cat((out_s, out_s.new_zeros(b, k - kk)), 1)
            out_l = torch.cat((out_l, out_l.new_zeros(b, k - kk)), 1)
        num = ok.to(torch.int64).sum(1)
        n_above = above.to(torch.int64).sum(1)
        n_valid = valid.to(torch.int64).sum(1)
        truncated = (num < k) & ((first_changed < n_valid) | (n_above > c))
        return out_b, out_s, out_l, num, truncated

    @staticmethod
    def _check(raw: torch.Tensor) -> None:
        if not isinstance(raw, torch.Tensor):
            raise InputError(f"postprocess input must be a tensor (B, 4+nc, A), got {type(raw).__name__}")
        if raw.dim() != 3 or raw.shape[1] < 5:
            raise InputError(f"postprocess input must be (B, 4+nc, A) with nc >= 1, got shape {tuple(raw.shape)}; "
                             "pass the eval-mode output of YOLOv8")
        if not raw.is_floating_point():
            raise InputError(f"postprocess input must be floating point, got {raw.dtype}")
        if raw.shape[2] == 0:
            raise InputError("postprocess input has no anchors (A = 0)")


__all__ = ["Detections", "YOLOv8Postprocess", "ONNX_INPUT_NAMES",
           "ONNX_OUTPUT_NAMES", "MAX_WH"]
