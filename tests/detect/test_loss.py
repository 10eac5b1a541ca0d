"""YOLOv8 loss: parity with the frozen upstream evaluation, and edge cases."""

from __future__ import annotations

import pytest
import torch

from crackess import InputError
from crackess.detect import HeadOutput, YOLOv8, make_anchors
from crackess.detect.loss import DetTargets, TaskAlignedAssigner, YOLOv8Loss


def _head(lp) -> HeadOutput:
    hw = [tuple(x) for x in lp["feat_hw"]]
    a, s = make_anchors(hw)
    return HeadOutput(lp["pred_boxes_logits"].clone(), lp["pred_scores_logits"].clone(), a, s, hw)


def test_loss_parity(loss_parity, one_thread):
    lp = loss_parity
    res = YOLOv8Loss(nc=1)(_head(lp), DetTargets(lp["batch_idx"], lp["cls"], lp["bboxes_xywhn"]))
    err = (res.loss_vec - lp["loss_vec"]).abs()
    rel = (err / lp["loss_vec"].abs()).max().item()
    print(f"loss_vec ours {res.loss_vec.tolist()} ref {lp['loss_vec'].tolist()}: "
          f"max |Δ| {err.max().item():.3e}, max rel {rel:.3e}")
    assert rel <= 1e-5
    assert torch.allclose(res.total, lp["total"].sum(), rtol=1e-5)
    a = res.assignment
    assert torch.equal(a.fg_mask, lp["fg_mask"])
    assert a.fg_mask.sum(1).tolist() == [30, 10]
    assert torch.equal(a.target_gt_idx, lp["target_gt_idx"])
    fg = lp["fg_mask"]
    box_err = (a.target_bboxes[fg] - lp["target_bboxes_px"][fg]).abs().max().item()
    print(f"target boxes max |Δ| {box_err:.3e} px")
    assert box_err <= 1e-4


def test_loss_backpropagates(loss_parity):
    lp = loss_parity
    head = _head(lp)
    head.box_logits.requires_grad_(True)
    head.cls_logits.requires_grad_(True)
    YOLOv8Loss(1)(head, DetTargets(lp["batch_idx"], lp["cls"], lp["bboxes_xywhn"])).total.backward()
    assert head.box_logits.grad.abs().sum() > 0 and head.cls_logits.grad.abs().sum() > 0
    assert torch.isfinite(head.box_logits.grad).all()


def test_small_boxes_are_widened_to_16px_for_candidates():
    anc, st = make_anchors([(8, 8), (4, 4), (2, 2)])
    pix = anc * st
    gt = torch.tensor([[[30.0, 30.0, 33.0, 33.0]]])  # 3 px box between anchors at 28 and 36
    cand84 = TaskAlignedAssigner(min_side=16.0)._candidates(pix, gt)
    cand83 = TaskAlignedAssigner(min_side=0.0)._candidates(pix, gt)
    assert cand83.sum() == 0 and cand84.sum() > 0


def test_images_without_boxes():
    m = YOLOv8("n", 1).train()
    out = m(torch.rand(2, 3, 64, 64))
    empty = DetTargets(torch.zeros(0), torch.zeros(0, 1), torch.zeros(0, 4))
    res = YOLOv8Loss(1)(out, empty)
    assert res.loss_vec[0] == 0 and res.loss_vec[2] == 0 and res.loss_vec[1] > 0
    res.total.backward()
    # one image with a box, one without
    some = DetTargets(torch.tensor([1.0]), torch.zeros(1, 1), torch.tensor([[0.5, 0.5, 0.4, 0.3]]))
    res = YOLOv8Loss(1)(m(torch.rand(2, 3, 64, 64)), some)
    assert not res.assignment.fg_mask[0].any() and res.assignment.fg_mask[1].any()


def test_bad_targets_and_outputs():
    m = YOLOv8("n", 1)
    with pytest.raises(InputError, match="batch_idx"):
        YOLOv8Loss(1)(m.train()(torch.rand(1, 3, 64, 64)),
                      DetTargets(torch.tensor([3.0]), torch.zeros(1, 1), torch.full((1, 4), 0.5)))
    with pytest.raises(InputError, match="HeadOutput"):
        YOLOv8Loss(1)(m.eval()(torch.rand(1, 3, 64, 64)), DetTargets(torch.zeros(0), torch.zeros(0, 1),
                                                                      torch.zeros(0, 4)))
