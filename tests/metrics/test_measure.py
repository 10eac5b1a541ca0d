"""crackess.metrics.measure on synthetic shapes of known size and on real masks."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from crackess.data.boxes import label_cracks
from crackess.data.io import read_mask
from crackess.errors import InputError
from crackess.data.boxes import boxes_from_labels
from crackess.metrics.measure import _measure_crop, measure_cracks, measure_labels, skeleton_length, skeletonize


def test_horizontal_bar_200x5():
    m = np.zeros((40, 260), bool)
    m[10:15, 30:230] = True
    (c,) = measure_cracks(m)
    assert c.length_px == pytest.approx(200, abs=2)
    assert c.max_width_px == pytest.approx(5, abs=1) and c.mean_width_px == pytest.approx(5, abs=1)
    assert c.orientation_deg == pytest.approx(0.0, abs=1e-6) and c.elongation > 0.99
    assert c.bbox_xyxy == (30.0, 10.0, 230.0, 15.0) and c.area_px == 1000


def test_vertical_bar_orientation():
    m = np.zeros((120, 20), bool)
    m[10:110, 8:11] = True
    (c,) = measure_cracks(m)
    assert c.orientation_deg == pytest.approx(90.0, abs=1e-6)
    assert c.length_px == pytest.approx(100, abs=2) and c.mean_width_px == pytest.approx(3, abs=1)


def test_thin_diagonal_line():
    m = np.zeros((200, 200), np.uint8)
    cv2.line(m, (10, 190), (190, 10), 1, 1)  # bottom-left to top-right, 8-connected
    (c,) = measure_cracks(m)
    assert c.length_px == pytest.approx(180 * math.sqrt(2), abs=3)
    assert c.orientation_deg == pytest.approx(45.0, abs=0.5)
    assert c.max_width_px == pytest.approx(1, abs=1)


def test_thick_diagonal_band():
    # A band of known perpendicular width 7 and length 250 along the falling diagonal (135 degrees).
    # (cv2.line's thickness is not the drawn width, so the band is built from pixel centres.)
    r, c = np.mgrid[0:240, 0:240] + 0.5
    across = (c - r) / math.sqrt(2)
    along = (c + r) / math.sqrt(2)
    m = (np.abs(across) < 3.5) & (along >= 45) & (along < 295)
    (c,) = measure_cracks(m)
    assert c.length_px == pytest.approx(250, rel=0.03)
    assert c.mean_width_px == pytest.approx(7, abs=1.5)
    assert c.orientation_deg == pytest.approx(135.0, abs=0.5)


def test_ring():
    m = np.zeros((160, 160), np.uint8)
    cv2.circle(m, (80, 80), 60, 1, -1)
    cv2.circle(m, (80, 80), 53, 0, -1)  # ring of radii 54..60: width 7, mid radius 57
    (c,) = measure_cracks(m)
    circumference = 2 * math.pi * 57
    # 8-neighbour steps overestimate curves by ~5 % (documented); no endpoints on a closed ring
    assert 1.0 <= c.length_px / circumference <= 1.08
    assert c.mean_width_px == pytest.approx(7, abs=1.5)
    assert c.elongation < 0.05
    skel = skeletonize(m)
    n, _ = cv2.connectedComponents(skel.astype(np.uint8), connectivity=8)
    assert n - 1 == 1
    assert skeleton_length(skel) == pytest.approx(c.length_px)


def test_tiny_shapes_and_empty():
    assert measure_cracks(np.zeros((5, 5), bool)) == []
    dot = np.zeros((5, 5), bool)
    dot[2, 2] = True
    (c,) = measure_cracks(dot)
    assert c.length_px == pytest.approx(1.0) and c.max_width_px == 1.0 and c.area_px == 1
    block = np.zeros((6, 6), bool)
    block[2:4, 2:4] = True  # Zhang-Suen erases 2x2 blocks; the fallback keeps a pixel
    (c,) = measure_cracks(block)
    assert c.length_px > 0 and c.max_width_px >= 1
    edge = np.ones((3, 50), bool)  # touching the image border: the border counts as background
    (c,) = measure_cracks(edge)
    assert c.max_width_px == pytest.approx(3, abs=1) and c.length_px == pytest.approx(50, abs=2)


def test_millimetres_and_json():
    m = np.zeros((40, 260), bool)
    m[10:15, 30:230] = True
    m[30:33, 10:50] = True
    cs = measure_cracks(m, mm_per_px=0.5)
    assert [c.index for c in cs] == [1, 2]
    for c in cs:
        assert c.length_mm == pytest.approx(0.5 * c.length_px)
        assert c.max_width_mm == pytest.approx(0.5 * c.max_width_px)
        assert c.area_mm2 == pytest.approx(0.25 * c.area_px)
    assert measure_cracks(m)[0].length_mm is None
    json.dumps([c.to_dict() for c in cs])


def test_merge_gap_joins_fragments():
    m = np.zeros((20, 120), bool)
    m[8:11, 0:50] = True
    m[8:11, 55:110] = True
    assert len(measure_cracks(m)) == 2
    (c,) = measure_cracks(m, merge_gap=5)
    assert c.length_px == pytest.approx(105, abs=4) and c.area_px == 315


@pytest.mark.parametrize("name", ["crack500_448", "crackforest_cfd"])
def test_real_masks_skeleton_properties(data_dir, name):
    for f in sorted((data_dir / name / "masks").glob("*.png"))[:6]:
        mask = read_mask(f)
        skel = skeletonize(mask)
        assert not (skel & ~mask).any()
        s = skel.astype(np.uint8)
        blocks = s[:-1, :-1] & s[1:, :-1] & s[:-1, 1:] & s[1:, 1:]
        assert not blocks.any()  # one pixel thin: no 2x2 block survives
        labels, n = label_cracks(mask, merge_gap=0, min_area=1)
        k, _ = cv2.connectedComponents(s, connectivity=8)
        assert k - 1 == len(np.unique(labels[skel]))  # thinning never splits an instance
        cs = measure_labels(labels, n, mm_per_px=1.0)
        assert len(cs) == n
        assert all(c.length_px > 0 and c.max_width_px >= c.mean_width_px >= 1 - 1e-6 for c in cs)
        assert all(0 <= c.orientation_deg < 180 for c in cs)


def _one_by_one(labels, n, mm=None):
    """The per-instance reference: each instance cut out of its box and measured alone."""
    boxes = boxes_from_labels(labels, n)
    out = []
    for i in range(n):
        x0, y0, x1, y1 = (int(v) for v in boxes[i])
        out.append(_measure_crop(np.pad(labels[y0:y1, x0:x1] == i + 1, 1), i + 1, boxes[i], mm))
    return out


def _assert_same(frame, ref):
    assert len(frame) == len(ref)
    for a, b in zip(frame, ref):
        assert (a.index, a.area_px, a.bbox_xyxy, a.max_width_px) == (b.index, b.area_px, b.bbox_xyxy, b.max_width_px)
        # sums in another order (float64 bincounts against float32 array sums)
        assert a.length_px == pytest.approx(b.length_px, rel=1e-6)
        assert a.mean_width_px == pytest.approx(b.mean_width_px, rel=1e-6)
        assert a.elongation == pytest.approx(b.elongation, abs=1e-9)
        if b.elongation > 1e-6:     # a round instance has no axis to compare
            d = abs(a.orientation_deg - b.orientation_deg)
            assert min(d, 180 - d) < 1e-6
        for f in ("length_mm", "max_width_mm", "mean_width_mm", "area_mm2"):
            u, v = getattr(a, f), getattr(b, f)
            assert (u is None and v is None) or u == pytest.approx(v, rel=1e-6)


@pytest.mark.parametrize("merge_gap", [0, 10])
def test_frame_wide_measurement_equals_each_instance_measured_alone(data_dir, merge_gap):
    # real thin-crack masks, many instances per mask, boxes that overlap and touch the border
    files = sorted((data_dir / "deepcrack" / "masks").glob("*.png"))[:4]
    files += sorted((data_dir / "crackforest_cfd" / "masks").glob("*.png"))[:4]
    files += sorted((data_dir / "nha12d_dev" / "masks").glob("*.png"))[:2]     # full survey frames
    assert files
    seen = 0
    for f in files:
        labels, n = label_cracks(read_mask(f), merge_gap=merge_gap, min_area=1)
        _assert_same(measure_labels(labels, n, mm_per_px=0.25), _one_by_one(labels, n, 0.25))
        seen += n
    assert seen > (40 if merge_gap == 0 else 20)


def test_frame_wide_measurement_on_shapes_thinning_erases_and_at_every_box_parity():
    rng = np.random.default_rng(3)
    m = np.zeros((90, 120), bool)
    m[0:2, 0:2] = True                  # a 2x2 block at the corner: thinning erases it
    m[40:42, 117:119] = True            # and one near the right edge
    m[10:13, 20:80] = True              # a bar
    m[60:89, 5] = True                  # a one-pixel line down to the border
    for dy, dx in ((0, 0), (0, 1), (1, 0), (1, 1)):
        # the same staircase at the four parities of its box origin: corner passes follow the box
        y, x = 20 + dy + 25 * (dx + 2 * dy) % 50, 90 + dx
        for k in range(12):
            m[y + k, x + k:x + k + 2] = True
    m[70:88, 30:110] |= rng.random((18, 80)) < 0.35          # speckle: many small instances
    labels, n = label_cracks(m, merge_gap=0, min_area=1)
    ref = _one_by_one(labels, n)
    _assert_same(measure_labels(labels, n), ref)
    # a shape measures the same wherever it lies (each instance thins in its own box's checkerboard)
    stair = np.zeros((40, 40), bool)
    for k in range(14):
        stair[5 + k, 5 + k:5 + k + 3] = True
    for dy, dx in ((0, 1), (1, 0), (1, 1)):
        moved = np.roll(stair, (dy, dx), (0, 1))
        (a,), (b,) = measure_cracks(stair), measure_cracks(moved)
        assert (a.length_px, a.mean_width_px, a.max_width_px) == (b.length_px, b.mean_width_px, b.max_width_px)


def test_bad_labels():
    lab = np.zeros((6, 6), np.int32)
    lab[1, 1], lab[4, 4] = 1, 3
    with pytest.raises(InputError, match="mark none"):
        measure_labels(lab, 3)          # label 2 marks no pixel
    with pytest.raises(InputError, match="1..n with n=2"):
        measure_labels(lab, 2)          # a value above n
    with pytest.raises(InputError, match="1..n"):
        measure_labels(-lab, 3)
    for bad in (-1, 2.0, True, None):
        with pytest.raises(InputError, match="n must be"):
            measure_labels(lab, bad)
    assert measure_labels(np.zeros((3, 3), np.uint8), 0) == []


def test_bad_input():
    m = np.zeros((5, 5), bool)
    for bad in (0, -1.0, float("nan"), "1", True):
        with pytest.raises(InputError, match="mm_per_px"):
            measure_cracks(m, mm_per_px=bad)
    with pytest.raises(InputError, match="only 0 and 1"):
        measure_cracks(np.full((4, 4), 0.3))
    with pytest.raises(InputError, match="labels"):
        measure_labels(np.zeros((4, 4), np.float32), 0)
    with pytest.raises(InputError, match="2-D"):
        skeletonize(np.zeros((2, 2, 2), bool))
