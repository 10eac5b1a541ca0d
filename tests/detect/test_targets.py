"""Boxes from crack masks and their placement on the training canvas."""

from __future__ import annotations

import numpy as np
import torch

from crackess.data.io import read_mask
from crackess.detect.targets import crack_boxes, place, targets_from_boxes


def test_real_mask_gives_boxes_inside_the_image(data_dir):
    stem = (data_dir / "uav_crack_kaggle" / "splits" / "train.txt").read_text().split()[0]
    mask = read_mask(data_dir / "uav_crack_kaggle" / "masks" / f"{stem}.png")
    boxes = crack_boxes(mask)
    h, w = mask.shape
    assert len(boxes) >= 1 and boxes.dtype == np.float32
    assert (boxes[:, 0] >= 0).all() and (boxes[:, 2] <= w).all() and (boxes[:, 3] <= h).all()
    ys, xs = np.nonzero(mask)
    # every crack pixel of a kept crack lies in some box
    inside = np.zeros(len(xs), bool)
    for x0, y0, x1, y1 in boxes:
        inside |= (xs >= x0) & (xs < x1) & (ys >= y0) & (ys < y1)
    assert inside.mean() > 0.99


def test_fragments_merge_by_gap():
    m = np.zeros((100, 100), bool)
    m[10:12, 10:40] = True
    m[10:12, 45:80] = True  # 5 px gap: same crack
    m[70:72, 10:40] = True  # far away: its own crack
    b = crack_boxes(m, merge_gap=10)
    assert b.tolist() == [[10, 10, 80, 12], [10, 70, 40, 72]]
    assert len(crack_boxes(m, merge_gap=0)) == 3
    assert crack_boxes(np.zeros((20, 20), bool)).shape == (0, 4)


def test_place_is_a_square_letterbox_without_rng():
    img = np.full((100, 200, 3), 50, np.uint8)
    p = place(img, np.array([[0, 0, 200, 100], [50, 25, 100, 75]], np.float32), 64)
    assert p.image.shape == (64, 64, 3)
    np.testing.assert_allclose(p.boxes, [[0, 16, 64, 48], [16, 24, 32, 40]], atol=1e-4)
    assert (p.image[:10] == 114).all() and (p.image[30] == 50).all()


def test_random_placement_moves_boxes_with_the_image():
    rng = np.random.default_rng(0)
    img = np.zeros((128, 128, 3), np.uint8)
    img[40:60, 30:90] = 255
    box = np.array([[30, 40, 90, 60]], np.float32)
    for _ in range(20):
        p = place(img, box, 96, rng)
        assert ((p.boxes >= 0) & (p.boxes <= 96)).all()
        for x0, y0, x1, y1 in p.boxes:
            xi0, yi0, xi1, yi1 = int(np.ceil(x0)) + 1, int(np.ceil(y0)) + 1, int(x1) - 1, int(y1) - 1
            if xi1 > xi0 and yi1 > yi0:
                assert p.image[yi0:yi1, xi0:xi1].mean() > 200  # the bright bar is where its box says


def test_targets_from_boxes_normalise_and_skip_empty_images():
    t = targets_from_boxes([np.zeros((0, 4)), np.array([[0, 0, 32, 16]]), torch.tensor([[16.0, 16, 64, 64]])],
                           (64, 64))
    assert t.batch_idx.tolist() == [1, 2]
    torch.testing.assert_close(t.bboxes, torch.tensor([[0.25, 0.125, 0.5, 0.25], [0.625, 0.625, 0.75, 0.75]]))
    e = targets_from_boxes([np.zeros((0, 4))], (64, 64))
    assert e.bboxes.shape == (0, 4) and e.cls.shape == (0, 1)
