"""The mask-quality score: its box features are exact sums over tiles, and its file keeps its cut."""

from __future__ import annotations

import pytest
import torch

from crackess import CheckpointError, InputError
from crackess.segment.mask_score import (
    SCALAR_FEATURES,
    MaskScoreHead,
    box_feature_sums,
    box_features,
    box_image_sums,
    box_tile_coverage,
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


def test_feature_sums_over_tiles_equal_one_tile_holding_the_whole_box():
    torch.manual_seed(0)
    emb = torch.randn(1, 8, 4, 4)
    low = torch.randn(1, 1, 16, 16) * 3
    whole = box_feature_sums(emb, low, torch.tensor([[0.0, 0, 64, 64]]), torch.tensor([[0.0, 0, 64, 64]]), 64, 0.0)
    # the same box split by the two halves of the tile, each seen as its own tile
    halves = torch.tensor([[0.0, 0, 32, 64], [32.0, 0, 64, 64]])
    parts = []
    for i, t in enumerate(halves):
        sub_e, sub_l = emb.clone(), low.clone()
        keep = slice(0, 2) if i == 0 else slice(2, 4)
        cols = torch.zeros(4, dtype=torch.bool)
        cols[keep] = True
        # the tile frame of a half: its pixels shifted to the left edge, the rest padding
        sub_e = torch.zeros_like(emb)
        sub_e[..., : 2] = emb[..., cols]
        sub_l = torch.zeros_like(low)
        sub_l[..., : 8] = low[..., cols.repeat_interleave(4)]
        tile = torch.tensor([[t[0], t[1], t[0] + 64, t[3]]])           # a full-size tile frame
        box = torch.tensor([[t[0], t[1], t[2], t[3]]])
        parts.append(box_feature_sums(sub_e, sub_l, box, tile, 64, 0.0))
    assert torch.allclose(parts[0] + parts[1], whole, atol=1e-4)


def test_image_sums_tell_a_straight_line_from_a_wandering_one():
    s = 64
    final = torch.full((2, 1, s, s), -5.0)
    final[0, 0, 32, 8:56] = 5.0
    ys = (32 + 10 * torch.sin(torch.arange(s) / 4)).long()
    final[1, 0, ys[8:56], torch.arange(8, 56)] = 5.0
    grey = torch.full((2, s, s), 0.6)
    grey[final[:, 0] > 0] = 0.2                                      # the lines are dark
    tiles = torch.tensor([[0.0, 0, 64, 64], [100, 0, 164, 64]])
    sums = box_image_sums(grey, final, tiles, tiles, s, 0.0).sum(0)
    f = box_features(torch.zeros(2, 2 * 4 + 5), torch.ones(2), tiles, 64.0, 16.0, sums, 1.0)
    names = {n: i for i, n in enumerate(SCALAR_FEATURES)}
    scal = f[:, 2 * 4:]
    assert float(scal[0, names["thinness"]]) < 0.05 < float(scal[1, names["thinness"]])
    assert float(scal[0, names["contrast"]]) > 0 and float(scal[0, names["mask_grey"]]) == pytest.approx(0.2)
    assert float(scal[0, names["hr_share"]]) == pytest.approx(48 / 64 / 64)


def test_image_sums_refuse_mismatched_maps():
    with pytest.raises(InputError, match="box_image_sums"):
        box_image_sums(torch.zeros(1, 8, 8), torch.zeros(1, 1, 4, 4), torch.zeros(1, 4), torch.zeros(1, 4), 8, 0.0)


def test_the_head_file_keeps_its_cut_and_refuses_a_bad_one(tmp_path):
    head = MaskScoreHead(embed_dim=4, hidden=8)
    head.min_mask_score = 0.3
    head.save(tmp_path / "s.pt")
    back = MaskScoreHead.from_checkpoint(tmp_path / "s.pt")
    assert back.min_mask_score == 0.3 and back.config == head.config
    x = torch.randn(5, back.num_features)
    assert torch.equal(back(x), head.eval()(x))
    head.save(tmp_path / "bad.pt", meta={"min_mask_score": 7})
    with pytest.raises(CheckpointError, match="min_mask_score"):
        MaskScoreHead.from_checkpoint(tmp_path / "bad.pt")
    with pytest.raises(InputError, match="features"):
        back(torch.zeros(2, 3))


def test_a_scalar_only_head_ignores_the_embeddings():
    head = MaskScoreHead(embed_dim=4, hidden=8, embeddings=False).eval()
    x = torch.randn(3, head.num_features)
    y = x.clone()
    y[:, :8] = 100.0
    assert torch.equal(head(x), head(y))
