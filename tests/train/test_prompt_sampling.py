"""Error-region point sampling (SAM's interactive training) and oracle points."""

from __future__ import annotations

import torch

from crackess.train.prompt_sampling import oracle_points, sample_error_points


def test_points_fall_on_the_error_with_the_right_label():
    target = torch.zeros(3, 1, 32, 32)
    target[:, :, 10:12, 5:25] = 1
    pred = torch.zeros(3, 1, 32, 32, dtype=torch.bool)
    pred[1] = target[1] > 0                      # sample 1: perfect
    pred[2, :, 20:22, 5:25] = True               # sample 2: a false crack and a miss
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        pts, labs = sample_error_points(pred, target, generator=gen)
        assert pts.shape == (3, 1, 2) and labs.shape == (3, 1)
        x, y = pts[0, 0].long()
        assert labs[0, 0] == 1 and target[0, 0, y, x] == 1          # a missed crack pixel: positive
        assert labs[1, 0] == -1 and pts[1].abs().sum() == 0          # no error: unused slot
        x, y = pts[2, 0].long()
        assert (labs[2, 0] == 1 and target[2, 0, y, x] == 1) or (labs[2, 0] == 0 and pred[2, 0, y, x])


def test_points_are_pixel_centres_and_valid_region_is_respected():
    target = torch.zeros(1, 1, 8, 8)
    target[0, 0, 3, 4] = 1
    valid = torch.ones(1, 1, 8, 8, dtype=torch.bool)
    pts, labs = sample_error_points(torch.zeros(1, 1, 8, 8), target, valid)
    assert pts[0, 0].tolist() == [4.5, 3.5] and labs.item() == 1
    pts, labs = sample_error_points(torch.zeros(1, 1, 8, 8), target, ~valid)
    assert labs.item() == -1


def test_oracle_points_alternate_positive_and_negative():
    target = torch.zeros(2, 1, 16, 16)
    target[:, :, 4:6, 2:14] = 1
    pred = torch.zeros(2, 1, 16, 16)
    pred[:, :, 10:12, 2:14] = 5.0                # logits: a false crack, and the real one missed
    pred[1] = torch.where(target[1] > 0, 5.0, -5.0)   # sample 1: perfect
    pts, labs = oracle_points(pred, target, 4, generator=torch.Generator().manual_seed(0))
    assert pts.shape == (2, 4, 2) and labs[0].tolist() == [1, 0, 1, 0] and labs[1].tolist() == [-1] * 4
    for (x, y), lab in zip(pts[0].long().tolist(), labs[0].tolist()):
        assert (target[0, 0, y, x] == 1) == (lab == 1)
