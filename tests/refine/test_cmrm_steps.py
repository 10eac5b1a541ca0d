"""Every tensor CMRM step against the NumPy/OpenCV reference of the paper's algorithm."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from crackess.refine import candidates as A2
from crackess.refine import components as CC
from crackess.refine import erosion as E
from crackess.refine import reference as R


def test_ellipse_rows_rebuild_the_opencv_kernel():
    for k in E.KERNEL_SIZES:
        widths = E.ellipse_half_widths(k)
        c = k // 2
        rebuilt = np.zeros((k, k), np.uint8)
        for r, w in enumerate(widths):
            rebuilt[c + r, c - w:c + w + 1] = rebuilt[c - r, c - w:c + w + 1] = 1
        assert np.array_equal(rebuilt, E.ellipse_kernel(k)), k


def test_erosion_equals_cv2_for_every_kernel(mask_pairs):
    maps = np.stack([m for m, _, _ in mask_pairs[:6]] + [np.ones((128, 128), bool)])
    bank = E.erode_bank(torch.from_numpy(maps)[:, None])
    for i, m in enumerate(maps):
        for j, k in enumerate(E.KERNEL_SIZES):
            assert np.array_equal(bank[i, j].numpy(), E.erode_ellipse_cv(m.astype(np.uint8), k) > 0), (i, k)


def test_per_crop_kernel_sizes(mask_pairs):
    maps = np.stack([m for m, _, _ in mask_pairs[:5]])
    sizes = torch.tensor([3, 7, 15, 23, 31])
    out = E.erode_ellipse(torch.from_numpy(maps)[:, None], sizes)
    for i in range(5):
        assert np.array_equal(out[i, 0].numpy(), E.erode_ellipse_cv(maps[i].astype(np.uint8), int(sizes[i])) > 0)


def test_connected_components_do_not_split_real_cracks(mask_pairs):
    maps = np.stack([m for m, _, _ in mask_pairs] + [np.eye(128, dtype=bool) | np.eye(128, dtype=bool)[::-1]])
    lab = CC.connected_components(torch.from_numpy(maps)).numpy()
    for i, m in enumerate(maps):
        n, ref = cv2.connectedComponents(m.astype(np.uint8), connectivity=8)
        pairs = set(zip(lab[i][m].tolist(), ref[m].tolist()))
        assert len(pairs) == n - 1 == len(np.unique(lab[i][m])), i  # same partition
        # roots carry their own index: the smallest linear index of the component
        for v in np.unique(lab[i][m]):
            assert np.flatnonzero((lab[i] == v).ravel()).min() == v


def test_a_long_thin_spiral_stays_one_component():
    img = np.zeros((128, 128), np.uint8)
    pts = [(int(64 + r * np.cos(t)), int(64 + r * np.sin(t))) for t, r in zip(np.linspace(0, 12 * np.pi, 900),
                                                                              np.linspace(2, 60, 900))]
    for a, b in zip(pts, pts[1:]):
        cv2.line(img, a, b, 1, 1)
    n, _ = cv2.connectedComponents(img, connectivity=8)
    lab = CC.connected_components(torch.from_numpy(img > 0)[None])[0]
    assert len(torch.unique(lab[torch.from_numpy(img > 0)])) == n - 1 == 1


def test_component_table_matches_contours(mask_pairs):
    maps = [E.erode_ellipse_cv(m.astype(np.uint8), 3) > 0 for m, _, _ in mask_pairs[:12]]
    comps = CC.component_table(torch.from_numpy(np.stack(maps)), capacity=64, min_area=50)
    for i, m in enumerate(maps):
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        ref = sorted(cv2.boundingRect(c) for c in contours if cv2.contourArea(c) > 50)
        v = comps.valid[i]
        mine = sorted(zip(comps.x[i][v].int().tolist(), comps.y[i][v].int().tolist(), comps.w[i][v].int().tolist(),
                          comps.h[i][v].int().tolist()))
        assert mine == ref, i


def test_bit_quad_area_is_contour_area_for_simple_shapes():
    shapes = []
    for draw in (lambda im: cv2.rectangle(im, (10, 20), (40, 29), 1, -1),
                 lambda im: cv2.circle(im, (64, 64), 20, 1, -1),
                 lambda im: cv2.line(im, (5, 5), (100, 70), 1, 1),
                 lambda im: cv2.ellipse(im, (60, 60), (40, 10), 30, 0, 360, 1, -1)):
        im = np.zeros((128, 128), np.uint8)
        draw(im)
        shapes.append(im)
    comps = CC.component_table(torch.from_numpy(np.stack(shapes) > 0), capacity=4, min_area=-1)
    for i, im in enumerate(shapes):
        (c,), _ = cv2.findContours(im, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        assert comps.area[i][comps.valid[i]].tolist() == [pytest.approx(cv2.contourArea(c))]


def _run_centres(values: np.ndarray) -> list[int]:
    """The paper's find-centers, written plainly: ``run[len(run) // 2]`` of each run of non-zeros."""
    idx = np.flatnonzero(values)
    if idx.size == 0:
        return []
    return [int(run[len(run) // 2]) for run in np.split(idx, np.flatnonzero(np.diff(idx) != 1) + 1)]


def test_both_forms_of_the_middle_centre_match_find_centers():
    rng = np.random.default_rng(3)
    rows = (rng.random((200, 40)) < 0.45).astype(np.float32)
    rows[:3] = 0
    pos, found, _ = A2.middle_run_centre(torch.from_numpy(rows))
    cv_form = A2.middle_centres(rows.astype(np.uint8))
    for i, r in enumerate(rows):
        c = _run_centres(r)
        assert bool(found[i]) == bool(c) == (cv_form[i] is not None)
        if c:
            assert int(pos[i]) == c[len(c) // 2] == cv_form[i]


def test_slice_candidates_match_extract_points(mask_pairs):
    maps = [E.erode_ellipse_cv(m.astype(np.uint8), 5) for m, _, _ in mask_pairs[:12]]
    er = torch.from_numpy(np.stack(maps) > 0)
    comps = CC.component_table(er, capacity=64, min_area=50)
    cands = A2.slice_candidates(er.float(), comps)
    for i, m in enumerate(maps):
        ref = sorted(R.candidate_points(m, 50))
        mine = sorted(tuple(int(v) for v in p) for p, ok in zip(cands.xy[i], cands.valid[i]) if ok)
        assert mine == ref, i


@pytest.mark.parametrize("capacity", [16, 5])
def test_factored_and_sparse_component_statistics_agree(mask_pairs, capacity):
    """The graph's statistics (from the 2 x 2 block map, slot one-hots factored into two small
    tables) against the eager scatter-reduce over pixels, on real eroded maps, scattered specks
    (more components than slots) and odd-sized maps; 5 slots is not a multiple of the 8-plane
    factor."""
    import torch.nn.functional as F

    gen = torch.Generator().manual_seed(1)
    real = torch.from_numpy(np.stack([E.erode_ellipse_cv(m.astype(np.uint8), 3) > 0 for m, _, _ in mask_pairs[:10]]))
    specks = torch.rand(2, *real.shape[1:], generator=gen) < 0.05
    odd = [torch.rand(3, 45, 61, generator=gen) < p for p in (0.1, 0.4, 0.7)] + [torch.rand(2, 3, 9, generator=gen) < 0.5]
    overflowed = False
    for maps in [torch.cat([real, specks])] + odd:
        b, h, w = maps.shape
        blocks, blab = CC._label_blocks(maps, None)
        root = blocks.occupied * (blab == blocks.label).float()
        nb = root.shape[-2] * root.shape[-1]
        k = min(capacity, nb)
        top, _ = torch.topk((root * (h * w - blocks.label)).reshape(b, nb), k, dim=1)
        valid, root_id = top > 0, float(h * w) - top
        overflowed |= int(root.flatten(1).sum(1).max()) > k
        lab = CC._pixel_labels(blab, maps)
        quad = (F.avg_pool2d(maps.float()[:, None], 2, stride=1) * 4.0)[:, 0]
        qval = (quad > 3.5).float() + 0.5 * ((quad > 2.5) & (quad < 3.5)).float()
        qlab = -F.max_pool2d(-lab[:, None], 2, stride=1)[:, 0]
        factored = CC._component_stats_factored(blocks, blab, root, CC._block_sums(CC._area_shares(maps)), k, w)
        sparse = CC._component_stats_sparse(lab, qlab, qval, root_id, valid)
        for d, s in zip(factored, sparse):
            assert torch.equal(torch.where(valid, d, 0.0), torch.where(valid, s, 0.0)), (h, w)
    assert overflowed                                          # some maps overflow the table


def test_block_labels_are_the_pixel_labels_of_odd_and_tiny_maps():
    """Labels found on 2 x 2 blocks (odd sides padded with background) against
    ``cv2.connectedComponents`` on maps of odd, thin and tiny sizes, at several densities."""
    gen = torch.Generator().manual_seed(4)
    for h, w in ((45, 61), (1, 7), (7, 1), (2, 2), (3, 3), (33, 32)):
        for p in (0.3, 0.5, 0.6, 0.8):
            fg = torch.rand(5, h, w, generator=gen) < p
            lab = CC.connected_components(fg).numpy()
            for i, m in enumerate(fg.numpy()):
                n, ref = cv2.connectedComponents(m.astype(np.uint8), connectivity=8)
                assert len(set(zip(lab[i][m].tolist(), ref[m].tolist()))) == n - 1 == len(np.unique(lab[i][m]))
                for v in np.unique(lab[i][m]):
                    assert np.flatnonzero((lab[i] == v).ravel()).min() == v
                assert (lab[i][~m] == h * w).all()


def test_offset_and_gated_run_minimum_give_the_same_rounds(mask_pairs, monkeypatch):
    """The offset scan (two ops a doubling step) and the gated one it replaces on small maps
    (kept for maps too large for exact offset keys) give the same labels after every round,
    not only at convergence: the Loop's round cap relies on it."""
    assert CC._offset_groups(256, 256) is not None and CC._offset_groups(400, 400) is None
    gen = torch.Generator().manual_seed(3)
    maps = [torch.from_numpy(np.stack([m for m, _, _ in mask_pairs[:6]]))]
    maps += [torch.rand(4, 45, 61, generator=gen) < p for p in (0.4, 0.6, 0.8)]
    with_offsets = [[CC.connected_components(fg, k) for k in (1, 2, None)] for fg in maps]
    monkeypatch.setattr(CC, "_offset_groups", lambda h, w: None)
    for fg, got in zip(maps, with_offsets):
        for k, labels in zip((1, 2, None), got):
            assert torch.equal(labels, CC.connected_components(fg, k)), k


def test_empty_maps_and_full_maps_label_correctly():
    fg = torch.zeros(3, 20, 30, dtype=torch.bool)
    fg[1] = True
    fg[2, 5, 7] = True
    lab = CC.connected_components(fg)
    assert torch.equal(lab[0], torch.full((20, 30), 600.0))
    assert torch.equal(lab[1], torch.zeros(20, 30))
    assert lab[2, 5, 7] == 5 * 30 + 7 and int((lab[2] < 600).sum()) == 1


def test_erosion_of_narrow_and_tiny_maps_equals_cv2():
    """Rows without background are as far from it as a row can be, on both sides and for rows
    outside the map, however narrow the map: a 4-pixel-wide map once eroded under a 31 kernel."""
    gen = np.random.default_rng(0)
    for h, w in [(1, 1), (1, 4), (3, 2), (40, 4), (4, 40), (5, 5), (2, 33)]:
        maps = [np.ones((h, w), bool), gen.random((h, w)) < 0.8, gen.random((h, w)) < 0.5]
        bank = E.erode_bank(torch.from_numpy(np.stack(maps))[:, None])
        for i, m in enumerate(maps):
            for j, k in enumerate(E.KERNEL_SIZES):
                assert np.array_equal(bank[i, j].numpy(), E.erode_ellipse_cv(m.astype(np.uint8), k) > 0), (h, w, i, k)



def test_the_exported_erosion_rows_need_only_the_largest_kernel_and_tolerate_one_round_more(mask_pairs):
    """Exported graphs erode in one Loop over the kernel rows up to the batch's largest kernel.
    Stopping there, one round later (ONNX-TensorRT's Loop import is reported to run one more),
    or at the bank's largest kernel all give ``cv2.erode``; one round short does not."""
    maps = torch.from_numpy(np.stack([m for m, _, _ in mask_pairs[:4]]))
    sizes = torch.tensor([3, 7, 5, 9])
    c_max = max(E.KERNEL_SIZES) // 2
    rad = E.horizontal_radius(maps, reach=c_max)
    thr = torch.from_numpy(E._row_thresholds(max(E.KERNEL_SIZES)))[sizes]
    centre = maps & (rad >= thr[:, c_max].reshape(-1, 1, 1))
    want = np.stack([E.erode_ellipse_cv(m.numpy().astype(np.uint8), int(k)) > 0 for m, k in zip(maps, sizes)])
    rows = E._rows_loop()
    for reach in (4, 5, c_max):                                   # 9 // 2 = 4: the largest kernel's reach
        assert np.array_equal(rows(rad, centre, thr, torch.tensor(reach), c_max).numpy(), want), reach
    assert not np.array_equal(rows(rad, centre, thr, torch.tensor(3), c_max).numpy(), want)
