"""The high-resolution mask head: identity at start, loading, bad input, ONNX parity."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import crackess
from crackess.segment import EdgeSAM
from crackess.segment.hr_head import HRMaskHead


def _inputs(b=2, s=64, c=48, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, 3, s, s, generator=g), torch.randn(b, c, s // 4, s // 4, generator=g),
            torch.randn(b, 1, s // 4, s // 4, generator=g))


def test_an_untrained_head_is_the_bilinear_upsampling():
    head = HRMaskHead().eval()
    img, early, low = _inputs()
    out = head(img, early, low)
    assert out.shape == (2, 1, 64, 64)
    assert torch.equal(out, F.interpolate(low, (64, 64), mode="bilinear", align_corners=False))


def test_a_trained_head_changes_the_mask_and_keeps_gradients():
    torch.manual_seed(0)
    head = HRMaskHead()
    torch.nn.init.normal_(head.out.weight, 0, 0.1)
    img, early, low = _inputs()
    low.requires_grad_(True)
    out = head(img, early, low)
    assert not torch.allclose(out, F.interpolate(low, (64, 64), mode="bilinear", align_corners=False))
    out.sum().backward()
    assert low.grad is not None and head.image_branch[0][0].weight.grad is not None


def test_it_reads_the_encoders_early_features():
    seg = EdgeSAM(img_size=64).eval()
    x = torch.randn(1, 3, 64, 64)
    emb, early = seg.image_encoder.forward_with_early(x)
    assert torch.equal(emb, seg.image_encoder(x)) and early.shape == (1, 48, 16, 16)
    assert HRMaskHead()(x, early, torch.zeros(1, 1, 16, 16)).shape == (1, 1, 64, 64)


def test_save_and_load_round_trip(tmp_path):
    torch.manual_seed(1)
    head = HRMaskHead(width=8)
    torch.nn.init.normal_(head.out.weight, 0, 0.1)
    head.eval()
    head.save(tmp_path / "hr.pt", half=False)
    back = HRMaskHead.from_checkpoint(tmp_path / "hr.pt")
    assert back.width == 8
    args = _inputs()
    assert torch.equal(head(*args), back(*args))


def test_bad_files_and_inputs_are_typed_errors(tmp_path):
    seg = EdgeSAM(img_size=64)
    seg.save(tmp_path / "seg.pt")
    with pytest.raises(crackess.CheckpointError, match="not 'crackess-hr-head'"):
        HRMaskHead.from_checkpoint(tmp_path / "seg.pt")
    from crackess.checkpoints import atomic_save, make_checkpoint

    atomic_save(make_checkpoint("crackess-hr-head", HRMaskHead().state_dict(), {"width": -3}), tmp_path / "b.pt")
    with pytest.raises(crackess.CheckpointError, match="width"):
        HRMaskHead.from_checkpoint(tmp_path / "b.pt")
    head = HRMaskHead()
    img, early, low = _inputs()
    with pytest.raises(crackess.InputError, match="early"):
        head(img, early[:, :10], low)
    with pytest.raises(crackess.InputError, match="low_res"):
        head(img, early, low[:1])
    with pytest.raises(crackess.InputError, match="image"):
        head(img[:, :1], early, low)


def test_onnx_matches_pytorch(tmp_path):
    import onnxruntime as ort

    torch.manual_seed(2)
    head = HRMaskHead()
    for p in head.parameters():
        torch.nn.init.normal_(p, 0, 0.1) if p.dim() > 1 else None
    head.eval()
    args = _inputs(b=1)
    path = tmp_path / "hr.onnx"
    torch.onnx.export(head, args, str(path), input_names=["image", "early", "low_res"], output_names=["mask"],
                      opset_version=16, dynamo=False)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {n: a.numpy() for n, a in zip(["image", "early", "low_res"], args)})[0]
    with torch.no_grad():
        want = head(*args).numpy()
    assert np.abs(got - want).max() < 1e-4
