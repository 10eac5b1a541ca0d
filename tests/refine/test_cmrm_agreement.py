"""The whole point extraction agrees with the reference; fixed-capacity outputs; edge cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import crackess
from crackess.refine.engines import CMRMPointExtractor, extract_prompts
from crackess.refine.erosion import KERNEL_SIZES
from crackess.refine.reference import reference_cmrm_points


def _point_set(points, labels):
    return sorted((int(x), int(y), int(lab)) for (x, y), lab in zip(points, labels) if lab >= 0)


@pytest.mark.parametrize("points", [2, 4, 6])
def test_deterministic_agreement_on_real_masks(mask_pairs, points, device):
    m = torch.from_numpy(np.stack([a for a, _, _ in mask_pairs]))[:, None].to(device)
    m2 = torch.from_numpy(np.stack([b for _, b, _ in mask_pairs]))[:, None].to(device)
    k = torch.tensor([i for _, _, i in mask_pairs], device=device)
    out = extract_prompts(m, m2, k, points)
    assert out.points.device.type == device.type
    out = type(out)(**{f: v.cpu() if isinstance(v, torch.Tensor) else v for f, v in vars(out).items()})
    assert out.points.shape == (len(mask_pairs), points, 2) and out.labels.shape == (len(mask_pairs), points)
    agree = 0
    for i, (a, b, ki) in enumerate(mask_pairs):
        ref = reference_cmrm_points(a, b, KERNEL_SIZES[ki], points // 2)
        same = _point_set(out.points[i].numpy(), out.labels[i].numpy()) == _point_set(ref.points, ref.labels)
        agree += same
        assert bool(out.refine[i]) == ref.refine
        assert np.array_equal(out.diff[i].numpy(), ref.diff_eroded > 0)
        assert np.array_equal(out.inter[i].numpy(), ref.inter_eroded > 0)
    rate = agree / len(mask_pairs)
    print(f"{points}-point agreement with the reference: {agree}/{len(mask_pairs)} = {rate:.3f}")
    assert rate == 1.0


def test_labels_are_negatives_then_positives_padded_with_minus_one():
    m = torch.zeros(3, 1, 64, 64, dtype=torch.bool)
    m2 = torch.zeros_like(m)
    m[0, :, 10:40, 10:40] = True            # crop 0: M only -> negatives only
    m[1, :, 5:60, 5:60] = True              # crop 1: M and M' agree -> positives only
    m2[1] = m[1]
    out = extract_prompts(m, m2, torch.zeros(3, dtype=torch.long), 4)
    assert out.labels[0].tolist() == [0, 0, -1, -1]
    assert out.labels[1].tolist() == [-1, -1, 1, 1]
    assert out.labels[2].tolist() == [-1, -1, -1, -1] and not out.refine[2]   # empty crop: keep M
    assert (out.points[2] == 0).all()


def test_full_crop_and_one_pixel_cracks():
    full = torch.ones(1, 1, 64, 64, dtype=torch.bool)
    out = extract_prompts(full, full, torch.tensor([0]), 6)
    ref = reference_cmrm_points(full[0, 0].numpy(), full[0, 0].numpy(), 3, 3)
    assert _point_set(out.points[0], out.labels[0]) == _point_set(ref.points, ref.labels)
    assert (out.labels[0, 3:] == 1).all()
    thin = torch.zeros(1, 1, 64, 64, dtype=torch.bool)
    thin[0, 0, 30, 2:60] = True  # one pixel wide: erosion removes it, nothing to prompt
    out = extract_prompts(thin, torch.zeros_like(thin), torch.tensor([0]), 4)
    assert not out.refine[0]


def test_random_mode_is_seeded_and_picks_valid_candidates(mask_pairs):
    m = torch.from_numpy(np.stack([a for a, _, _ in mask_pairs[:8]]))[:, None]
    m2 = torch.from_numpy(np.stack([b for _, b, _ in mask_pairs[:8]]))[:, None]
    k = torch.zeros(8, dtype=torch.long)
    ext = CMRMPointExtractor(points=4, deterministic=False)
    a = ext(m, m2, k, generator=torch.Generator().manual_seed(5))
    b = ext(m, m2, k, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a.points, b.points) and torch.equal(a.labels, b.labels)
    det = extract_prompts(m, m2, k, 4)
    assert torch.equal(a.labels, det.labels)
    # Random points are still candidates of the same maps (Algorithm 2's slice centres).
    from crackess.refine.reference import candidate_points

    for i in range(8):
        negs = set(candidate_points(det.diff[i].numpy().astype(np.uint8)))
        poss = set(candidate_points(det.inter[i].numpy().astype(np.uint8)))
        for (x, y), lab in zip(a.points[i].tolist(), a.labels[i].tolist()):
            if lab >= 0:
                assert (int(x), int(y)) in (poss if lab == 1 else negs)


def test_same_input_same_output_and_batch_independence(mask_pairs):
    m = torch.from_numpy(np.stack([a for a, _, _ in mask_pairs[:6]]))[:, None]
    m2 = torch.from_numpy(np.stack([b for _, b, _ in mask_pairs[:6]]))[:, None]
    k = torch.tensor([0, 1, 2, 3, 4, 5])
    full = extract_prompts(m, m2, k, 4)
    again = extract_prompts(m, m2, k, 4)
    assert torch.equal(full.points, again.points)
    for i in range(6):
        one = extract_prompts(m[i:i + 1], m2[i:i + 1], k[i:i + 1], 4)
        assert torch.equal(one.points[0], full.points[i]) and torch.equal(one.labels[0], full.labels[i])


def test_bad_arguments():
    m = torch.zeros(2, 1, 32, 32, dtype=torch.bool)
    with pytest.raises(crackess.InputError, match="2, 4 or 6"):
        extract_prompts(m, m, torch.zeros(2, dtype=torch.long), 3)
    with pytest.raises(crackess.InputError, match=r"\(B, 1, H, W\)"):
        extract_prompts(m[:, 0], m[:, 0], torch.zeros(2, dtype=torch.long), 4)
    with pytest.raises(crackess.InputError, match="entries for 2 crops"):
        extract_prompts(m, m, torch.zeros(3, dtype=torch.long), 4)
    with pytest.raises(crackess.InputError, match="weights"):
        extract_prompts(m, m, torch.zeros(2, 3), 4)
    with pytest.raises(crackess.InputError, match="0..14"):
        extract_prompts(m, m, torch.tensor([0, 99]), 4)
    thin = torch.ones(2, 1, 1, 9, dtype=torch.bool)
    with pytest.raises(crackess.InputError, match="at least 2 x 2"):
        extract_prompts(thin, thin, torch.zeros(2, dtype=torch.long), 4)
    small = torch.ones(1, 1, 2, 2, dtype=torch.bool)
    assert extract_prompts(small, small, torch.zeros(1, dtype=torch.long), 4).points.shape == (1, 4, 2)
    from crackess.refine.erosion import erode_ellipse

    with pytest.raises(crackess.InputError, match="odd"):
        erode_ellipse(m, 4)
    assert erode_ellipse(m, 3).shape == m.shape  # a plain int size works
