"""The YOLOv8 detection loss: task-aligned assignment, BCE, CIoU and DFL.

Follows the 8.4.x rules described in the fixture notes (ARCHITECTURE.md §7),
including the widening of small boxes to 16 px for the anchor-in-box test.
Frames: targets arrive normalised to the network input; the assigner works
in input pixels; box and DFL terms are computed in grid units (pixels divided
by each anchor's stride).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import InputError
from .box_ops import ciou, xywh_to_xyxy
from .model import REG_MAX, HeadOutput, decode_boxes


@dataclass
class DetTargets:
    """Ground truth for a batch, upstream's flat layout.

    * ``batch_idx`` ``(N,)``: image index of each box;
    * ``cls`` ``(N, 1)``: class id (float);
    * ``bboxes`` ``(N, 4)``: cx, cy, w, h normalised to the network input ``[0, 1]``.
    """

    batch_idx: torch.Tensor
    cls: torch.Tensor
    bboxes: torch.Tensor


@dataclass
class Assignment:
    """Result of :class:`TaskAlignedAssigner` for ``B`` images and ``A`` anchors.

    ``target_bboxes (B, A, 4)`` xyxy input pixels; ``target_scores (B, A, nc)``
    soft targets; ``fg_mask (B, A)`` positives; ``target_gt_idx (B, A)`` index of
    the assigned box among the image's boxes (0 for negatives).
    """

    target_labels: torch.Tensor
    target_bboxes: torch.Tensor
    target_scores: torch.Tensor
    fg_mask: torch.Tensor
    target_gt_idx: torch.Tensor


@dataclass
class LossOutput:
    """``total`` is what to backpropagate (``loss_vec.sum() * B``); ``loss_vec`` is
    the detached gained ``[box, cls, dfl]``; ``assignment`` is kept for inspection."""

    total: torch.Tensor
    loss_vec: torch.Tensor
    assignment: Assignment


class TaskAlignedAssigner(nn.Module):
    """Assigns anchors to boxes by ``score^alpha · CIoU^beta`` (top-k per box).

    ``min_side`` is the 8.4.x widening: for the inside-the-box test only, a
    box side shorter than it is widened to it about the centre (16 px, the
    middle stride). Set ``min_side=0`` for releases ≤ 8.3.
    """

    def __init__(self, topk: int = 10, num_classes: int = 1, alpha: float = 0.5, beta: float = 6.0,
                 eps: float = 1e-9, min_side: float = 16.0):
        super().__init__()
        self.topk, self.nc, self.alpha, self.beta, self.eps, self.min_side = topk, num_classes, alpha, beta, eps, min_side

    @torch.no_grad()
    def forward(self, pd_scores: torch.Tensor, pd_bboxes: torch.Tensor, anc_points: torch.Tensor,
                gt_labels: torch.Tensor, gt_bboxes: torch.Tensor, mask_gt: torch.Tensor) -> Assignment:
        """``pd_scores (B, A, nc)`` sigmoid scores, ``pd_bboxes (B, A, 4)`` and
        ``anc_points (A, 2)`` in pixels, ``gt_labels (B, M, 1)``, ``gt_bboxes (B, M, 4)``
        xyxy pixels, ``mask_gt (B, M, 1)`` real-box mask."""
        b, a = pd_scores.shape[:2]
        m = gt_bboxes.shape[1]
        dev = pd_scores.device
        if m == 0:
            return Assignment(torch.full((b, a), self.nc, device=dev, dtype=torch.long),
                              torch.zeros_like(pd_bboxes), torch.zeros_like(pd_scores),
                              torch.zeros(b, a, dtype=torch.bool, device=dev),
                              torch.zeros(b, a, dtype=torch.long, device=dev))

        in_gts = self._candidates(anc_points, gt_bboxes)  # (B, M, A)
        cand = in_gts * mask_gt
        metric, overlaps = self._metrics(pd_scores, pd_bboxes, gt_labels, gt_bboxes, cand.bool())
        topk_mask = self._topk(metric, mask_gt.expand(-1, -1, self.topk).bool())
        mask_pos = topk_mask * in_gts * mask_gt  # (B, M, A)

        # an anchor claimed by several boxes goes to the one it overlaps most
        fg = mask_pos.sum(-2)
        if fg.max() > 1:
            multi = (fg.unsqueeze(1) > 1).expand(-1, m, -1)
            best = overlaps.argmax(1)
            is_best = torch.zeros_like(mask_pos).scatter_(1, best.unsqueeze(1), 1)
            mask_pos = torch.where(multi, is_best, mask_pos).float()
            fg = mask_pos.sum(-2)
        gt_idx = mask_pos.argmax(-2)  # (B, A)

        batch_off = torch.arange(b, device=dev, dtype=torch.long)[:, None] * m
        flat_idx = gt_idx + batch_off
        labels = gt_labels.long().flatten()[flat_idx].clamp(min=0)  # (B, A)
        boxes = gt_bboxes.view(-1, 4)[flat_idx]
        scores = F.one_hot(labels, self.nc)
        scores = torch.where(fg[:, :, None].repeat(1, 1, self.nc) > 0, scores, 0)

        # soft score: rescale each box's metrics so its best positive gets its best IoU
        metric = metric * mask_pos
        pos_metric = metric.amax(-1, keepdim=True)
        pos_overlap = (overlaps * mask_pos).amax(-1, keepdim=True)
        norm = (metric * pos_overlap / (pos_metric + self.eps)).amax(-2).unsqueeze(-1)
        return Assignment(labels, boxes, scores * norm, fg.bool(), gt_idx)

    def _candidates(self, anc: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
        """``(B, M, A)``: anchor strictly inside the (widened) box."""
        if self.min_side > 0:
            c = (gt[..., :2] + gt[..., 2:]) / 2
            wh = (gt[..., 2:] - gt[..., :2]).clamp(min=self.min_side)
            gt = torch.cat((c - wh / 2, c + wh / 2), -1)
        b, m = gt.shape[:2]
        lt, rb = gt.view(-1, 1, 4).chunk(2, 2)
        d = torch.cat((anc[None] - lt, rb - anc[None]), 2).view(b, m, anc.shape[0], -1)
        return d.amin(3).gt_(self.eps).to(anc.dtype)

    def _metrics(self, pd_scores, pd_bboxes, gt_labels, gt_bboxes, cand):
        b, a = pd_scores.shape[:2]
        m = gt_bboxes.shape[1]
        overlaps = torch.zeros(b, m, a, dtype=pd_bboxes.dtype, device=pd_bboxes.device)
        box_scores = torch.zeros(b, m, a, dtype=pd_scores.dtype, device=pd_scores.device)
        bi = torch.arange(b, device=pd_scores.device).view(-1, 1).expand(-1, m)
        li = gt_labels.squeeze(-1).long()
        box_scores[cand] = pd_scores[bi, :, li][cand]
        pd = pd_bboxes.unsqueeze(1).expand(-1, m, -1, -1)[cand]
        gt = gt_bboxes.unsqueeze(2).expand(-1, -1, a, -1)[cand]
        overlaps[cand] = ciou(gt, pd).squeeze(-1).clamp_(0)
        metric = box_scores.pow(self.alpha) * overlaps.pow(self.beta)
        return metric, overlaps

    def _topk(self, metric: torch.Tensor, topk_mask: torch.Tensor) -> torch.Tensor:
        """One-hot ``(B, M, A)`` of each real box's ``topk`` best anchors."""
        k = min(self.topk, metric.shape[-1])
        _, idx = torch.topk(metric, k, dim=-1, largest=True)
        idx = idx.masked_fill(~topk_mask[..., :k], 0)
        count = torch.zeros(metric.shape, dtype=torch.int8, device=metric.device)
        ones = torch.ones_like(idx[:, :, :1], dtype=torch.int8)
        for j in range(k):
            count.scatter_add_(-1, idx[:, :, j:j + 1], ones)
        # padded boxes put all k picks on anchor 0; a count above 1 marks them
        count.masked_fill_(count > 1, 0)
        return count.to(metric.dtype)


def dfl_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Distribution focal loss: ``logits (N·4, 16)``, ``target (N, 4)`` in bins → ``(N, 1)``.

    Cross-entropy on the two bins around ``target``, weighted by closeness,
    averaged over the 4 sides.
    """
    lo = target.long()
    hi = lo + 1
    w_lo = hi - target
    w_hi = 1 - w_lo
    ce_lo = F.cross_entropy(logits, lo.view(-1), reduction="none").view(lo.shape)
    ce_hi = F.cross_entropy(logits, hi.view(-1), reduction="none").view(lo.shape)
    return (ce_lo * w_lo + ce_hi * w_hi).mean(-1, keepdim=True)


class YOLOv8Loss(nn.Module):
    """``YOLOv8Loss(nc)(head_output, targets) → LossOutput``.

    Gains ``box 7.5``, ``cls 0.5``, ``dfl 1.5``; ``total = loss_vec.sum() · B``
    (upstream returns ``loss_vec · B`` and the trainer backpropagates its sum).
    """

    proj: torch.Tensor

    def __init__(self, nc: int = 1, box: float = 7.5, cls: float = 0.5, dfl: float = 1.5, topk: int = 10,
                 min_side: float = 16.0):
        super().__init__()
        self.nc, self.gains = nc, (box, cls, dfl)
        self.assigner = TaskAlignedAssigner(topk=topk, num_classes=nc, min_side=min_side)
        self.register_buffer("proj", torch.arange(REG_MAX, dtype=torch.float32), persistent=False)

    def forward(self, out: HeadOutput, targets: DetTargets) -> LossOutput:
        if not isinstance(out, HeadOutput):
            raise InputError("YOLOv8Loss needs the train-mode HeadOutput of YOLOv8 (call model.train() first)")
        box_logits = out.box_logits.permute(0, 2, 1).contiguous()  # (B, A, 64)
        cls_logits = out.cls_logits.permute(0, 2, 1).contiguous()  # (B, A, nc)
        if cls_logits.shape[-1] != self.nc:
            raise InputError(f"loss built for nc={self.nc} but the head has {cls_logits.shape[-1]} classes")
        dtype = cls_logits.dtype
        b, a = cls_logits.shape[:2]
        anchors, strides = out.anchors, out.strides
        h_in, w_in = out.feat_hw[0][0] * int(strides[0, 0]), out.feat_hw[0][1] * int(strides[0, 0])
        scale = torch.tensor([w_in, h_in, w_in, h_in], dtype=dtype, device=cls_logits.device)

        gt_labels, gt_bboxes = self._pad_targets(targets, b, scale)
        mask_gt = gt_bboxes.sum(2, keepdim=True).gt_(0.0)

        dist = box_logits.view(b, a, 4, REG_MAX).softmax(3).matmul(self.proj.to(dtype))  # (B, A, 4) grid units
        pred_bboxes = decode_boxes(dist.transpose(1, 2), anchors, xywh=False).transpose(1, 2)  # (B, A, 4)

        asg = self.assigner(cls_logits.detach().sigmoid(), (pred_bboxes.detach() * strides).to(gt_bboxes.dtype),
                            anchors * strides, gt_labels, gt_bboxes, mask_gt)
        target_scores_sum = max(asg.target_scores.sum(), 1)

        loss_cls = F.binary_cross_entropy_with_logits(cls_logits, asg.target_scores.to(dtype),
                                                      reduction="none").sum() / target_scores_sum
        loss_box = cls_logits.new_zeros(())
        loss_dfl = cls_logits.new_zeros(())
        fg = asg.fg_mask
        if fg.any():
            tb = asg.target_bboxes / strides
            weight = asg.target_scores.sum(-1)[fg].unsqueeze(-1)
            iou = ciou(pred_bboxes[fg], tb[fg])
            loss_box = ((1.0 - iou) * weight).sum() / target_scores_sum
            ltrb = torch.cat((anchors[None] - tb[..., :2], tb[..., 2:] - anchors[None]), -1).clamp_(0, REG_MAX - 1 - 0.01)
            loss_dfl = (dfl_loss(box_logits[fg].view(-1, REG_MAX), ltrb[fg]) * weight).sum() / target_scores_sum

        vec = torch.stack((loss_box * self.gains[0], loss_cls * self.gains[1], loss_dfl * self.gains[2]))
        return LossOutput(vec.sum() * b, vec.detach(), asg)

    @staticmethod
    def _pad_targets(t: DetTargets, b: int, scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat targets → ``(B, M, 1)`` labels and ``(B, M, 4)`` xyxy pixel boxes, zero-padded."""
        dev = scale.device
        n = t.bboxes.shape[0] if t.bboxes.numel() else 0
        if n == 0:
            return torch.zeros(b, 0, 1, device=dev), torch.zeros(b, 0, 4, device=dev)
        bi = t.batch_idx.view(-1).long().to(dev)
        if bi.min() < 0 or bi.max() >= b:
            raise InputError(f"targets.batch_idx must lie in [0, {b}), got range [{int(bi.min())}, {int(bi.max())}]")
        counts = torch.bincount(bi, minlength=b)
        m = int(counts.max())
        labels = torch.zeros(b, m, 1, device=dev)
        boxes = torch.zeros(b, m, 4, device=dev, dtype=scale.dtype)
        for i in range(b):
            sel = bi == i
            k = int(sel.sum())
            if k:
                labels[i, :k] = t.cls.view(-1, 1)[sel].to(dev, labels.dtype)
                boxes[i, :k] = t.bboxes.view(-1, 4)[sel].to(dev, scale.dtype)
        boxes = xywh_to_xyxy(boxes * scale)
        return labels, boxes


__all__ = ["YOLOv8Loss", "TaskAlignedAssigner", "DetTargets", "Assignment", "LossOutput", "dfl_loss"]
