"""crackess.data.boxes: the crack rule, box frame, GT prompts and jitter."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from crackess.data.boxes import gt_box_prompts, jitter_boxes, label_cracks, mask_to_boxes
from crackess.data.io import read_mask
from crackess.errors import InputError

SETS = ["crack500_448", "uav_crack_kaggle", "uav75", "crackforest_cfd"]


def test_box_frame_is_pixel_edges():
    m = np.zeros((10, 10), bool)
    m[3, 5] = True
    assert mask_to_boxes(m, min_area=1).tolist() == [[5.0, 3.0, 6.0, 4.0]]
    m[3:7, 2:9] = True
    b = mask_to_boxes(m, min_area=1)
    assert b.dtype == np.float32 and b.tolist() == [[2.0, 3.0, 9.0, 7.0]]


def test_empty_mask():
    b = mask_to_boxes(np.zeros((8, 8), bool))
    assert b.shape == (0, 4) and b.dtype == np.float32
    assert gt_box_prompts(np.zeros((8, 8), bool)).shape == (0, 4)
    assert gt_box_prompts(np.zeros((8, 8), bool), mode="single").shape == (0, 4)


def test_merge_gap_boundary_horizontal_and_diagonal():
    m = np.zeros((5, 40), bool)
    m[2, 0:10] = True  # columns 0..9
    m[2, 15:21] = True  # columns 15..20: 5 background pixels between
    assert len(mask_to_boxes(m, min_area=1, merge_gap=4)) == 2
    assert mask_to_boxes(m, min_area=1, merge_gap=5).tolist() == [[0.0, 2.0, 21.0, 3.0]]
    d = np.zeros((10, 10), bool)
    d[0, 0] = True
    d[4, 3] = True  # chessboard distance 4: 3 background pixels between
    assert len(mask_to_boxes(d, min_area=1, merge_gap=2)) == 2
    assert len(mask_to_boxes(d, min_area=1, merge_gap=3)) == 1
    assert len(mask_to_boxes(m, min_area=1, merge_gap=0)) == 2


def test_merging_is_transitive():
    m = np.zeros((3, 60), bool)
    for c0 in (0, 15, 30):  # each 10 long, gaps of 5; first and last 25 apart
        m[1, c0:c0 + 10] = True
    assert mask_to_boxes(m, min_area=1, merge_gap=5).tolist() == [[0.0, 1.0, 40.0, 2.0]]


def test_parallel_diagonal_cracks_stay_apart():
    m = np.zeros((100, 100), np.uint8)
    cv2.line(m, (0, 40), (60, 100), 1, 1)
    cv2.line(m, (40, 0), (100, 60), 1, 1)
    b = mask_to_boxes(m, merge_gap=10)
    assert len(b) == 2  # their boxes overlap widely; their pixels are 40 px apart (chessboard)


def test_min_area_applies_after_grouping():
    m = np.zeros((5, 60), bool)
    m[2, 0:40:3] = True  # 14 single-pixel dots, 2 px apart: a dotted crack
    assert len(mask_to_boxes(m, min_area=10, merge_gap=0)) == 0
    assert mask_to_boxes(m, min_area=10, merge_gap=2).tolist() == [[0.0, 2.0, 40.0, 3.0]]
    m[4, 59] = True  # a lone speck far away
    assert len(mask_to_boxes(m, min_area=10, merge_gap=2)) == 1


def test_labels_are_raster_ordered_and_cover_only_mask():
    m = np.zeros((20, 20), bool)
    m[15:18, 2:5] = True
    m[1:3, 10:13] = True
    lab, n = label_cracks(m, merge_gap=0, min_area=1)
    assert n == 2 and lab[1, 10] == 1 and lab[15, 2] == 2
    assert ((lab > 0) == m).all() and lab.dtype == np.int32


@pytest.mark.parametrize("name", SETS)
def test_real_masks(data_dir, name):
    files = sorted((data_dir / name / "masks").glob("*.png"))[:12]
    for f in files:
        m = read_mask(f)
        # merge_gap=0 is OpenCV's own bounding rectangles of 8-connected components.
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
        ref = sorted((float(x), float(y), float(x + w), float(y + h)) for x, y, w, h, a in stats[1:] if a >= 16)
        assert sorted(map(tuple, mask_to_boxes(m, merge_gap=0).tolist())) == ref
        # Merged: kept pixels lie in their box, and distinct cracks are more than merge_gap apart.
        labels, k = label_cracks(m, merge_gap=10)
        boxes = mask_to_boxes(m, merge_gap=10)
        assert len(boxes) == k <= len(ref)
        for i in range(k):
            ys, xs = np.nonzero(labels == i + 1)
            x0, y0, x1, y1 = boxes[i]
            assert xs.min() == x0 and xs.max() + 1 == x1 and ys.min() == y0 and ys.max() + 1 == y1
            if i + 1 < k:
                # Chessboard distance from crack i to everything else must exceed gap + 1.
                dist = cv2.distanceTransform((labels != i + 1).astype(np.uint8), cv2.DIST_C, 3)
                others = (labels > 0) & (labels != i + 1)
                assert dist[others].min() > 11


def test_gt_box_prompt_modes(data_dir):
    m = read_mask(next(iter(sorted((data_dir / "crack500_448" / "masks").glob("*.png")))))
    merged = gt_box_prompts(m)
    comps = gt_box_prompts(m, mode="components")
    single = gt_box_prompts(m, mode="single")
    assert len(merged) <= len(comps)
    assert single.shape == (1, 4)
    ys, xs = np.nonzero(m)
    assert single[0].tolist() == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
    with pytest.raises(InputError, match="mode"):
        gt_box_prompts(m, mode="per-pixel")


def test_jitter_boxes():
    b = np.array([[10, 10, 50, 30], [0, 0, 5, 5]], np.float32)
    a1 = jitter_boxes(b, np.random.default_rng(0), image_size=(40, 60))
    a2 = jitter_boxes(b, np.random.default_rng(0), image_size=(40, 60))
    assert np.array_equal(a1, a2) and a1.dtype == np.float32 and a1.shape == (2, 4)
    assert not np.array_equal(a1, b)
    many = np.repeat(b[:1], 2000, axis=0)
    j = jitter_boxes(many, np.random.default_rng(1), scale=0.1, max_shift=3.0)
    assert np.abs(j - many).max() <= 3.0 + 1e-5
    # 10 % of a 40-wide box: per-coordinate std about 4 before clipping at 3
    assert 1.5 < np.abs(j[:, 0] - 10).mean() < 3.0
    c = jitter_boxes(np.array([[55, 35, 60, 40]]), np.random.default_rng(2), scale=2.0, max_shift=50,
                     image_size=(40, 60), min_size=4)
    assert (c[:, [0, 2]] >= 0).all() and (c[:, [0, 2]] <= 60).all() and (c[:, [1, 3]] <= 40).all()
    assert (c[:, 2] - c[:, 0] >= 4 - 1e-5).all() and (c[:, 3] - c[:, 1] >= 4 - 1e-5).all()
    assert jitter_boxes(np.zeros((0, 4)), np.random.default_rng(0)).shape == (0, 4)


def test_bad_input():
    m = np.zeros((8, 8), bool)
    with pytest.raises(InputError, match="min_area"):
        mask_to_boxes(m, min_area=-1)
    with pytest.raises(InputError, match="merge_gap"):
        mask_to_boxes(m, merge_gap=2.5)
    with pytest.raises(InputError, match="only 0 and 1"):
        mask_to_boxes(np.full((4, 4), 0.7))
    with pytest.raises(InputError, match="2-D"):
        mask_to_boxes(np.zeros((2, 4, 4), bool))
    with pytest.raises(InputError, match="Generator"):
        jitter_boxes(np.zeros((1, 4)), 0)
    with pytest.raises(InputError, match=r"\(K, 4\)"):
        jitter_boxes(np.zeros((2, 3)), np.random.default_rng(0))
    with pytest.raises(InputError, match="x1 >= x0"):
        jitter_boxes(np.array([[5, 0, 1, 1]]), np.random.default_rng(0))
    with pytest.raises(InputError, match="NaN"):
        jitter_boxes(np.array([[0, 0, np.nan, 1]]), np.random.default_rng(0))


def test_negative_box_holds_no_crack_and_none_when_there_is_no_room():
    from crackess.data.boxes import negative_box

    m = np.zeros((100, 120), bool)
    m[40:44, :60] = True
    for seed in range(20):
        b = negative_box(m, np.random.default_rng(seed), margin=3)
        if b is None:
            continue
        x0, y0, x1, y1 = (int(v) for v in b)
        assert 0 <= x0 < x1 <= 120 and 0 <= y0 < y1 <= 100
        grown = np.zeros_like(m)
        grown[37:47, :63] = True
        assert not grown[y0:y1, x0:x1].any()
    full = np.ones((50, 50), bool)
    assert negative_box(full, np.random.default_rng(0)) is None
    assert negative_box(np.zeros((50, 50), bool), np.random.default_rng(0)) is not None


def test_negative_boxes_share_one_dilation_and_the_draws_of_single_calls():
    from crackess.data.boxes import negative_box, negative_boxes

    m = np.zeros((100, 120), bool)
    m[40:44, :60] = True
    r1, r2 = np.random.default_rng(4), np.random.default_rng(4)
    many = negative_boxes(m, r1, 5)
    singles = [negative_box(m, r2) for _ in range(5)]
    assert 0 < len(many) <= 5
    assert [b.tolist() for b in many] == [b.tolist() for b in singles if b is not None]
    assert r1.random() == r2.random()
    assert negative_boxes(np.ones((50, 50), bool), np.random.default_rng(0), 3) == []
