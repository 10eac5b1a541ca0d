"""The mask-quality score: a box's score is the head's precision averaged over the box's crack
pixels, summed exactly over the tiles it spans; the head's file keeps its cut."""

from __future__ import annotations

import pytest
import torch

from crackess import CheckpointError, InputError
from crackess.segment.mask_score import (
    MaskScoreHead,
    box_score_sums,
    box_sum,
    box_tile_coverage,
    head_inputs,
    scores_from_sums,
)


def test_coverage_is_the_share_of_each_cell_inside_the_box():
    tiles = torch.tensor([[0.0, 0, 64, 64], [200, 200, 264, 264]])
    boxes = torch.tensor([[16.0, 8, 40, 64]])                     # 1.5 cells wide, 3.5 tall (cells of 16)
    ry, rx = box_tile_coverage(boxes, tiles, 64, 4)
    assert torch.allclose(rx[0, 0], torch.tensor([0.0, 1.0, 0.5, 0.0]))
    assert torch.allclose(ry[0, 0], torch.tensor([0.5, 1.0, 1.0, 1.0]))
    assert float(rx[1].abs().sum() * ry[1].abs().sum()) == 0.0    # a box off the tile reads nothing


def test_coverage_follows_the_tile_scale():
    # a 128-px tile seen at 64 model pixels: a box of 32 original pixels covers one 16-px cell
    ry, rx = box_tile_coverage(torch.tensor([[32.0, 32, 64, 64]]), torch.tensor([[0.0, 0, 128, 128]]), 64, 4)
    assert torch.allclose(rx[0, 0], torch.tensor([0.0, 1.0, 0.0, 0.0]))


def test_box_sum_is_the_three_way_contraction():
    torch.manual_seed(0)
    maps, ry, rx = torch.randn(3, 5, 8, 8), torch.rand(3, 4, 8), torch.rand(3, 4, 8)
    assert torch.allclose(box_sum(maps, ry, rx), torch.einsum("tfij,tki,tkj->tkf", maps, ry, rx), atol=1e-5)


def test_a_box_score_is_the_precision_over_its_crack_pixels_across_tiles():
    s, n = 64, 4
    final = torch.full((2, 1, s, s), -9.0)
    final[0, 0, 8, :] = 9.0                          # 64 crack pixels in the first tile's top row of cells
    final[1, 0, 40, :32] = 9.0                       # 32 in the second tile's third row of cells
    logits = torch.full((2, 1, n, n), -20.0)
    logits[0, 0, 0] = 20.0                           # the head trusts the first tile's pixels
    tiles = torch.tensor([[0.0, 0, 64, 64], [64.0, 0, 128, 64]])
    box = torch.tensor([[0.0, 0, 128, 64]])          # spans both tiles
    sums = box_score_sums(logits, final, box, tiles, s, 0.0)
    assert sums.shape == (2, 1, 2)
    assert torch.allclose(sums.sum(0), torch.tensor([[64.0, 96.0]]), atol=1e-3)
    assert float(scores_from_sums(sums.sum(0))[0]) == pytest.approx(64 / 96, abs=1e-4)
    # a box holding no crack pixel scores 0: dropping it changes nothing
    empty = box_score_sums(logits, final, torch.tensor([[0.0, 48, 64, 64]]), tiles, s, 0.0).sum(0)
    assert float(scores_from_sums(empty)[0]) == 0.0


def test_sums_refuse_mismatched_maps():
    with pytest.raises(InputError, match="box_score_sums"):
        box_score_sums(torch.zeros(1, 1, 3, 3), torch.zeros(1, 1, 8, 8), torch.zeros(1, 4), torch.zeros(1, 4), 8, 0.0)


def test_the_head_gives_one_logit_per_16_pixel_cell_and_refuses_other_inputs():
    head = MaskScoreHead(width=4).eval()
    x = head_inputs(torch.rand(2, 64, 64), torch.rand(2, 64, 64))
    assert x.shape == (2, 2, 64, 64) and head(x).shape == (2, 1, 4, 4)
    with pytest.raises(InputError, match="MaskScoreHead"):
        head(torch.zeros(1, 3, 64, 64))
    with pytest.raises(InputError, match="width"):
        MaskScoreHead(width=0)


def test_the_fused_head_is_the_same_function():
    torch.manual_seed(0)
    head = MaskScoreHead(width=4)
    for m in head.modules():                          # BatchNorm statistics that are not the identity
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    head.eval()
    x = torch.randn(2, 2, 64, 64)
    assert torch.allclose(head.fused()(x), head(x), atol=1e-4)
    with pytest.raises(CheckpointError, match="fused"):
        head.fused().save("never.pt")


def test_the_head_file_keeps_its_cut_and_refuses_a_bad_one(tmp_path):
    head = MaskScoreHead(width=4)
    head.min_mask_score = 0.3
    head.save(tmp_path / "s.pt")
    back = MaskScoreHead.from_checkpoint(tmp_path / "s.pt")
    assert back.min_mask_score == 0.3 and back.config == head.config
    x = torch.randn(2, 2, 32, 32)
    assert torch.equal(back(x), head.eval()(x))
    head.save(tmp_path / "bad.pt", meta={"min_mask_score": 7})
    with pytest.raises(CheckpointError, match="min_mask_score"):
        MaskScoreHead.from_checkpoint(tmp_path / "bad.pt")
