"""The refinement step: second decoder pass on the crop embedding, fallback, soft selection gradients."""

from __future__ import annotations

import pytest
import torch

import crackess
from crackess.refine import CrackMaskRefiner, KernelHead
from crackess.segment import EdgeSAM


@pytest.fixture(scope="module")
def seg():
    torch.manual_seed(0)
    return EdgeSAM(img_size=256).eval()


def _masks():
    m = torch.full((2, 1, 64, 64), -5.0)
    m[:, :, 5:60, 5:40] = 5.0
    m2 = m.clone()
    m2[:, :, 30:60] = -5.0
    m[1] = -5.0  # second crop: empty M -> no points -> keep M
    return m, m2


def _head():
    head = KernelHead()
    with torch.no_grad():
        head.fc[-1].bias.copy_(torch.linspace(3, -3, 15))  # prefer small kernels
    return head


def test_refines_with_the_decoder_only_and_falls_back_to_m(seg):
    m, m2 = _masks()
    emb = torch.randn(2, 256, 16, 16)
    boxes = torch.tensor([[20.0, 20.0, 160.0, 240.0]] * 2)
    calls = {"enc": 0, "dec": 0}
    h1 = seg.image_encoder.register_forward_hook(lambda *a: calls.__setitem__("enc", calls["enc"] + 1))
    h2 = seg.mask_decoder.register_forward_hook(lambda *a: calls.__setitem__("dec", calls["dec"] + 1))
    try:
        with torch.no_grad():
            out = CrackMaskRefiner(seg, points=4, work_size=64)(emb, boxes, m, m2)
    finally:
        h1.remove()
        h2.remove()
    assert calls == {"enc": 0, "dec": 1}
    assert out.low_res.shape == (2, 1, 64, 64)
    assert out.prompts.labels[0].tolist() == [0, 0, 1, 1]
    assert bool(out.prompts.refine[0]) and not bool(out.prompts.refine[1])
    assert torch.equal(out.low_res[1], m[1])          # no points: R = M
    assert not torch.equal(out.low_res[0], m[0])      # points: the decoder's new mask
    # low-res pixel p -> model-frame centre (p + 0.5) * 4 - 0.5
    p = out.prompts.points[0, 0]
    assert torch.allclose(out.points_model[0, 0], (p + 0.5) * 4 - 0.5)


def test_only_the_crops_with_points_are_decoded_again(seg):
    # crops 1 and 3 get no point (empty M): the prompted pass runs on crops 0 and 2 only, and
    # their masks are those of a pass over every crop
    m, m2 = _masks()
    m, m2 = torch.cat([m, m]), torch.cat([m2, m2])
    m[2, :, 10:50, 20:30] = 5.0
    emb = torch.randn(4, 256, 16, 16)
    boxes = torch.tensor([[20.0, 20.0, 160.0, 240.0]] * 4)
    seen = []
    hook = seg.mask_decoder.register_forward_hook(lambda mod, args, kw, out: seen.append(kw["image_embeddings"].shape[0]),
                                                  with_kwargs=True)
    ref = CrackMaskRefiner(seg, points=4, work_size=64)
    try:
        with torch.no_grad():
            out = ref(emb, boxes, m, m2)
    finally:
        hook.remove()
    assert out.prompts.refine.tolist() == [True, False, True, False] and seen == [2]
    with torch.no_grad():
        full, _ = seg.decode(emb, points=(out.points_model, out.prompts.labels), boxes=boxes, multimask_output=False,
                             dense_extra=ref._dense(out.points_model, out.prompts.labels))
    assert torch.allclose(out.low_res[[0, 2]], full[[0, 2]], atol=1e-5)
    assert torch.equal(out.low_res[[1, 3]], m[[1, 3]])
    # no crop with points: one crop still runs (a graph never decodes an empty batch), nothing changes
    with torch.no_grad():
        none = ref(emb[1::2], boxes[1::2], m[1::2], m2[1::2])
    assert torch.equal(none.low_res, m[1::2])


def test_zero_points_is_a_pass_through(seg):
    m, m2 = _masks()
    out = CrackMaskRefiner(seg, points=0)(torch.randn(2, 256, 16, 16), torch.zeros(2, 4), m, m2)
    assert torch.equal(out.low_res, m) and out.prompts.labels.shape == (2, 0)


def test_soft_selection_sends_gradients_to_the_head(seg):
    m, m2 = _masks()
    head = _head()
    ref = CrackMaskRefiner(seg, points=4, kernel_head=head, soft=True, work_size=64)
    out = ref(torch.randn(2, 256, 16, 16), torch.tensor([[20.0, 20.0, 160.0, 240.0]] * 2), m, m2)
    out.low_res[0].sum().backward()
    grads = [p.grad for p in head.parameters() if p.grad is not None]
    assert grads and sum(g.abs().sum() for g in grads) > 0
    assert out.prompts.soft_points is not None and out.prompts.soft_points.requires_grad


def test_hard_selection_has_no_gradient_path_to_the_head(seg):
    m, m2 = _masks()
    head = _head()
    out = CrackMaskRefiner(seg, points=4, kernel_head=head, soft=False, work_size=64)(
        torch.randn(2, 256, 16, 16), torch.tensor([[20.0, 20.0, 160.0, 240.0]] * 2), m, m2)
    assert out.kernel_logits is not None and out.kernel_index.shape == (2,)
    assert not out.points_model.requires_grad


def test_kernel_head_shapes_and_round_trip(tmp_path):
    head = KernelHead().eval()
    x = torch.rand(3, 2, 200, 150)
    logits = head(x)
    assert logits.shape == (3, 15)
    e = head.expected_index(logits)
    assert ((e >= 0) & (e <= 14)).all()
    head.save(tmp_path / "head.pt")
    back = KernelHead.from_checkpoint(tmp_path / "head.pt")
    assert torch.equal(back(x), logits)
    with pytest.raises(crackess.InputError, match="KernelHead expects"):
        head(torch.rand(1, 3, 64, 64))
    with pytest.raises(crackess.CheckpointError):
        EdgeSAM().save(tmp_path / "seg.pt")
        KernelHead.from_checkpoint(tmp_path / "seg.pt")


def test_bad_refiner_settings(seg):
    with pytest.raises(crackess.InputError, match="0, 2, 4 or 6"):
        CrackMaskRefiner(seg, points=3)
    with pytest.raises(crackess.InputError, match="fixed_kernel"):
        CrackMaskRefiner(seg, fixed_kernel=4)
    with pytest.raises(crackess.InputError, match="mixture"):
        CrackMaskRefiner(seg, soft="blend")
    with pytest.raises(crackess.InputError, match=r"\(B, 1, L, L\)"):
        CrackMaskRefiner(seg)(torch.zeros(1, 256, 16, 16), torch.zeros(1, 4), torch.zeros(1, 1, 8, 8),
                              torch.zeros(1, 1, 8, 4))


def test_masks_are_resized_to_the_work_size(seg):
    m, m2 = _masks()
    out = CrackMaskRefiner(seg, points=4, work_size=128)(torch.randn(2, 256, 16, 16),
                                                         torch.tensor([[20.0, 20.0, 160.0, 240.0]] * 2), m, m2)
    assert out.prompts.diff.shape == (2, 128, 128) and out.low_res.shape == (2, 1, 64, 64)
    p = out.prompts.points[0, 0]
    assert torch.allclose(out.points_model[0, 0], (p + 0.5) * 2 - 0.5)  # 256-px model / 128-px work frame


def test_mixture_selection_mixes_every_kernel_and_trains_the_head(seg):
    m, m2 = _masks()
    head = _head()
    emb = torch.randn(2, 256, 16, 16)
    boxes = torch.tensor([[20.0, 20.0, 160.0, 240.0]] * 2)
    ref = CrackMaskRefiner(seg, points=4, kernel_head=head, soft="mixture", work_size=64)
    out = ref(emb, boxes, m, m2)
    assert out.low_res.shape == (2, 1, 64, 64) and out.kernel_logits.shape == (2, 15)
    out.low_res[0].sum().backward()
    assert sum(p.grad.abs().sum() for p in head.parameters() if p.grad is not None) > 0
    # one-hot weights give exactly the hard refinement with that kernel (up to the logit round trip)
    with torch.no_grad():
        head.fc[-1].bias.fill_(0.0)
        head.fc[-1].bias[2] = 1e4
        head.fc[-1].weight.zero_()
        mix = ref(emb, boxes, m, m2).low_res
        hard = CrackMaskRefiner(seg, points=4, work_size=64)(emb, boxes, m, m2,
                                                             kernel_index=torch.tensor([2, 2])).low_res
    assert torch.equal(mix > 0, hard > 0)


def test_mixture_honours_the_recrop_fallback(seg):
    m, m2 = _masks()                           # crop 1: empty M, so no kernel finds a point there
    emb = torch.randn(2, 256, 16, 16)
    boxes = torch.tensor([[20.0, 20.0, 160.0, 240.0]] * 2)
    with torch.no_grad():
        for fallback, kept in (("initial", m), ("recrop", m2)):
            ref = CrackMaskRefiner(seg, points=4, kernel_head=_head(), soft="mixture", work_size=64,
                                   fallback=fallback)
            out = ref(emb, boxes, m, m2)
            assert not out.prompts.refine[1]
            assert torch.equal(out.low_res[1] > 0, kept[1] > 0)


def test_recrop_fallback_keeps_m_prime_where_no_point_was_found(seg):
    m, m2 = _masks()
    emb = torch.randn(2, 256, 16, 16)
    boxes = torch.tensor([[20.0, 20.0, 160.0, 240.0]] * 2)
    with torch.no_grad():
        paper = CrackMaskRefiner(seg, points=4, work_size=64)(emb, boxes, m, m2)
        recrop = CrackMaskRefiner(seg, points=4, work_size=64, fallback="recrop")(emb, boxes, m, m2)
    assert torch.equal(recrop.low_res[1], m2[1]) and torch.equal(paper.low_res[1], m[1])
    assert torch.equal(recrop.low_res[0], paper.low_res[0])     # refined crops are the same
    with pytest.raises(crackess.InputError, match="fallback"):
        CrackMaskRefiner(seg, points=4, fallback="best")


def test_negative_points_next_to_m_prime_are_dropped():
    from crackess.refine.prompts import CMRMPrompts
    from crackess.refine.refiner import clear_negatives

    m2 = torch.zeros(2, 1, 32, 32, dtype=torch.bool)
    m2[:, :, 10:12, 4:28] = True                       # the crack both passes found
    pts = torch.tensor([[[8, 14], [20, 30], [6, 11], [0, 0]],      # a negative 3 px below it, one far, a positive
                        [[9, 13], [0, 0], [0, 0], [0, 0]]])        # crop 1: its only point is a near negative
    labels = torch.tensor([[0, 0, 1, -1], [0, -1, -1, -1]])
    p = CMRMPrompts(points=pts, labels=labels, refine=torch.tensor([True, True]),
                    diff=torch.zeros(2, 32, 32, dtype=torch.bool), inter=torch.zeros(2, 32, 32, dtype=torch.bool))
    out = clear_negatives(p, m2, 4)
    assert out.labels.tolist() == [[-1, 0, 1, -1], [-1, -1, -1, -1]]
    assert out.refine.tolist() == [True, False]          # nothing left to prompt crop 1 with: it keeps its mask
    assert clear_negatives(p, m2, 1).labels.tolist() == [[0, 0, 1, -1], [0, -1, -1, -1]]   # 2-3 px away: kept


@pytest.mark.parametrize("clearance", [1, 3, 8])
def test_clearance_windows_match_a_max_pool_of_the_whole_map(clearance):
    import torch.nn.functional as F

    from crackess.refine.prompts import CMRMPrompts
    from crackess.refine.refiner import clear_negatives

    g = torch.Generator().manual_seed(clearance)
    b, h, w, n = 6, 40, 56, 8
    m2 = torch.rand(b, 1, h, w, generator=g) > 0.97                      # sparse specks
    pts = torch.stack([torch.randint(-3, w + 3, (b, n), generator=g),       # some outside the map: clamped
                       torch.randint(-3, h + 3, (b, n), generator=g)], -1).float()
    labels = torch.randint(-1, 2, (b, n), generator=g)
    p = CMRMPrompts(points=pts, labels=labels, refine=torch.ones(b, dtype=torch.bool),
                    diff=torch.zeros(b, h, w, dtype=torch.bool), inter=torch.zeros(b, h, w, dtype=torch.bool))
    near = F.max_pool2d(m2.float(), 2 * clearance + 1, stride=1, padding=clearance).reshape(b, -1) > 0.5
    xy = pts.long()
    hit = torch.gather(near, 1, xy[..., 1].clamp(0, h - 1) * w + xy[..., 0].clamp(0, w - 1))
    want = torch.where((labels == 0) & hit, -1, labels)
    out = clear_negatives(p, m2, clearance)
    assert torch.equal(out.labels, want) and bool(((labels == 0) & hit).any())
    assert torch.equal(out.refine, (want >= 0).any(1))


def test_neg_clearance_is_checked(seg):
    with pytest.raises(crackess.InputError, match="neg_clearance"):
        CrackMaskRefiner(seg, points=4, neg_clearance=-1)
