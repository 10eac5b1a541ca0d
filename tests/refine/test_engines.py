"""The OpenCV and tensor CMRM engines give the same prompts; ``auto`` picks by device; bad settings fail."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import crackess
from crackess.refine import CrackMaskRefiner, KernelHead
from crackess.refine.engines import check_engine, extract_prompts, extract_prompts_opencv, resolve_engine
from crackess.refine.erosion import KERNEL_SIZES
from crackess.refine.reference import reference_cmrm_points
from crackess.segment import EdgeSAM


def _batch(mask_pairs):
    """The real mask pairs with kernels 3 and 5 (larger ones erase most of these thin cracks at
    128 px, and a crop without points would prove nothing)."""
    m = torch.from_numpy(np.stack([a for a, _, _ in mask_pairs]))[:, None]
    m2 = torch.from_numpy(np.stack([b for _, b, _ in mask_pairs]))[:, None]
    k = torch.tensor([i % 2 for _, _, i in mask_pairs])
    return m, m2, k


@pytest.mark.parametrize("points", [2, 4, 6])
@pytest.mark.parametrize("kernels", ["small", "mixed"])
def test_engines_give_identical_prompts_on_real_masks(mask_pairs, points, kernels):
    m, m2, k = _batch(mask_pairs)
    if kernels == "mixed":
        k = torch.tensor([i for _, _, i in mask_pairs])    # sizes 3..17
    t = extract_prompts(m, m2, k, points)
    o = extract_prompts_opencv(m, m2, k, points)
    assert int(t.refine.sum()) >= (len(mask_pairs) // 2 if kernels == "small" else 5)   # the masks give points
    assert torch.equal(t.labels, o.labels)
    assert torch.equal(t.points, o.points)                        # same slots, same order
    assert torch.equal(t.refine, o.refine)
    assert torch.equal(t.diff, o.diff) and torch.equal(t.inter, o.inter)
    assert o.points.dtype == t.points.dtype and o.labels.dtype == t.labels.dtype
    for i, (a, b, _) in enumerate(mask_pairs):                   # and both equal the paper's algorithm
        ref = reference_cmrm_points(a, b, KERNEL_SIZES[int(k[i])], points // 2)
        got = sorted((int(x), int(y), int(lab)) for (x, y), lab in zip(o.points[i].tolist(), o.labels[i].tolist())
                     if lab >= 0)
        assert got == sorted((int(x), int(y), int(lab)) for (x, y), lab in zip(ref.points, ref.labels))
        assert np.array_equal(o.diff[i].numpy(), ref.diff_eroded > 0)


def test_the_tensor_engine_skips_empty_maps_without_changing_any_point(mask_pairs):
    # the engine runs only the maps with foreground; the full batch through every step gives
    # the same points, labels, eroded maps and overflow counts
    from crackess.refine._scan import as_bool
    from crackess.refine.candidates import slice_candidates
    from crackess.refine.components import component_table
    from crackess.refine.erosion import erode_for_kernel
    from crackess.refine.selection import select_candidates
    m, m2, k = _batch(mask_pairs)
    b = m.shape[0]
    m = torch.cat([m, torch.zeros_like(m[:3]), m[:2]])           # crops with no crack at all
    m2 = torch.cat([m2, torch.zeros_like(m2[:3]), m[:2]])        # and crops where M' is M: no difference
    k = torch.cat([k, torch.tensor([0, 1, 2, 0, 1])])
    t = extract_prompts(m, m2, k, 4, capacity=4)
    a, a2 = as_bool(m), as_bool(m2)
    maps = torch.cat([a & ~a2, a & a2])
    assert 0 < int(maps.flatten(1).any(1).sum()) < maps.shape[0]
    er, _ = erode_for_kernel(maps, k, repeat=2)
    comps = component_table(er, 4)
    pts, ok, _ = select_candidates(slice_candidates(er.float(), comps), 2, m.shape[-1])
    n = m.shape[0]
    assert torch.equal(t.diff, er[:n]) and torch.equal(t.inter, er[n:])
    assert torch.equal(t.labels, torch.cat([torch.where(ok[:n], 0, -1), torch.where(ok[n:], 1, -1)], 1))
    full = torch.cat([pts[:n], pts[n:]], 1)
    assert torch.equal(t.points, torch.where(t.labels[..., None] >= 0, full, 0.0))
    assert torch.equal(t.overflow, comps.overflow.reshape(2, n).T)
    assert int(t.overflow.sum()) > 0 and int(t.refine[:b].sum()) > 0       # capacity 4 overflows here
    assert not t.refine[b:b + 3].any()
    # all maps empty: one map still runs, and nothing comes back
    z = extract_prompts(torch.zeros_like(m[:3]), torch.zeros_like(m[:3]), k[:3], 4)
    assert not z.refine.any() and (z.labels == -1).all() and not z.diff.any()
    # every crop's kernel is checked, not only the kernels of crops that run
    with pytest.raises(crackess.InputError, match="kernel indices"):
        extract_prompts(torch.zeros_like(m[:2]), torch.zeros_like(m[:2]), torch.tensor([0, 99]), 4)


def test_both_engines_take_an_empty_batch():
    m = torch.zeros(0, 1, 64, 64, dtype=torch.bool)
    for fn in (extract_prompts, extract_prompts_opencv):
        r = fn(m, m, torch.zeros(0, dtype=torch.long), 4)
        assert r.points.shape == (0, 4, 2) and r.labels.shape == (0, 4) and r.refine.shape == (0,)
        assert r.diff.shape == r.inter.shape == (0, 64, 64) and r.overflow.shape == (0, 2)
        assert r.points.dtype == torch.float32 and r.labels.dtype == torch.long
    with pytest.raises(crackess.InputError, match="kernel"):
        extract_prompts(m, m, torch.zeros(2, dtype=torch.long), 4)
    # and the refiner around them, whose decoder then sees no prompt
    seg = EdgeSAM(img_size=64).eval()
    low = torch.zeros(0, 1, 16, 16)
    for engine in ("tensor", "opencv"):
        with torch.no_grad():
            out = CrackMaskRefiner(seg, points=4, engine=engine)(torch.zeros(0, 256, 4, 4), torch.zeros(0, 4), low, low)
        assert out.low_res.shape == (0, 1, 16, 16) and out.prompts.labels.shape == (0, 4)


def test_opencv_engine_accepts_logit_like_floats_and_rejects_soft_weights(mask_pairs):
    m, m2, k = _batch(mask_pairs[:3])
    hard = extract_prompts_opencv(m, m2, k, 4)
    soft = extract_prompts_opencv(m.float(), m2.float(), k, 4)
    assert torch.equal(hard.points, soft.points)
    with pytest.raises(crackess.InputError, match="integer kernel indices"):
        extract_prompts_opencv(m, m2, torch.full((3, 15), 1 / 15), 4)
    with pytest.raises(crackess.InputError, match="0..14"):
        extract_prompts_opencv(m, m2, torch.tensor([0, 1, 15]), 4)
    with pytest.raises(crackess.InputError, match="2, 4 or 6"):
        extract_prompts_opencv(m, m2, k, 3)
    with pytest.raises(crackess.InputError, match=r"\(B, 1, H, W\)"):
        extract_prompts_opencv(m[:, 0], m2[:, 0], k, 4)


def test_random_mode_draws_points_from_the_candidates(mask_pairs):
    m, m2, k = _batch(mask_pairs)
    det = extract_prompts_opencv(m, m2, k, 2)
    g = torch.Generator().manual_seed(3)
    rnd = extract_prompts_opencv(m, m2, k, 2, deterministic=False, generator=g)
    assert torch.equal(det.labels, rnd.labels)                  # the same maps give points
    on = rnd.labels >= 0
    assert not torch.equal(det.points[on], rnd.points[on])      # but not always the same ones
    for i, j in zip(*torch.nonzero(on, as_tuple=True)):
        x, y = rnd.points[i, j].long().tolist()
        eroded = rnd.diff[i] if rnd.labels[i, j] == 0 else rnd.inter[i]
        assert bool(eroded[y, x])                                # a point lies on its eroded map


def test_auto_picks_opencv_on_cpu_and_the_tensor_code_elsewhere():
    assert resolve_engine("auto", "cpu") == "opencv"
    assert resolve_engine("auto", torch.device("cuda", 0)) == "tensor"
    assert resolve_engine("auto", "cpu", soft=True) == "tensor"
    assert resolve_engine("tensor", "cpu") == "tensor"
    assert resolve_engine("opencv", "cpu") == "opencv"
    for bad in ("banana", "", None, 3):
        with pytest.raises(crackess.InputError, match="cmrm_engine must be one of"):
            check_engine(bad)


@pytest.fixture(scope="module")
def seg():
    torch.manual_seed(0)
    return EdgeSAM(img_size=256).eval()


def test_refiner_output_is_the_same_with_either_engine(seg, mask_pairs):
    m, m2, k = _batch(mask_pairs[:6])
    logit = lambda x: torch.nn.functional.interpolate(x.float() * 10 - 5, size=(64, 64))  # noqa: E731
    emb = torch.randn(6, 256, 16, 16)
    boxes = torch.tensor([[10.0, 10.0, 240.0, 240.0]] * 6)
    outs = {}
    for engine in ("tensor", "opencv", "auto"):
        ref = CrackMaskRefiner(seg, points=4, work_size=128, engine=engine)
        with torch.no_grad():
            outs[engine] = ref(emb, boxes, logit(m), logit(m2))
        assert ref.active_engine("cpu") == ("tensor" if engine == "tensor" else "opencv")
    assert bool(outs["tensor"].prompts.refine.any())
    for engine in ("opencv", "auto"):
        assert torch.equal(outs[engine].prompts.points, outs["tensor"].prompts.points)
        assert torch.equal(outs[engine].low_res, outs["tensor"].low_res)


def test_soft_training_refuses_the_opencv_engine(seg):
    with pytest.raises(crackess.InputError, match="soft kernel selection"):
        CrackMaskRefiner(seg, points=4, kernel_head=KernelHead(), soft=True, engine="opencv")
    ref = CrackMaskRefiner(seg, points=4, kernel_head=KernelHead(), soft=True, engine="auto")
    assert ref.active_engine("cpu") == "tensor"


def test_pipeline_reports_and_checks_its_engine(seg):
    assert crackess.Pipeline(seg, points=4).active_cmrm_engine == "opencv"
    assert crackess.Pipeline(seg, points=4, cmrm_engine="tensor").active_cmrm_engine == "tensor"
    with pytest.raises(crackess.InputError, match="cmrm_engine must be one of"):
        crackess.Pipeline(seg, points=4, cmrm_engine="gpu")
