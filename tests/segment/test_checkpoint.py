"""Loading accepts every layout users have and round-trips our own saves."""

from __future__ import annotations

import torch

from crackess.segment import EdgeSAM


def _same(a: EdgeSAM, b: EdgeSAM) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k].float(), sb[k].float()) for k in sa)


def test_nested_under_model_key(tmp_path, edgesam):
    torch.save({"model": edgesam.state_dict(), "epoch": 3}, tmp_path / "nested.pth")
    assert _same(EdgeSAM.from_checkpoint(tmp_path / "nested.pth"), edgesam)


def test_fp16_state_dict_is_cast_to_fp32(tmp_path, edgesam_ckpt, edgesam):
    raw = torch.load(edgesam_ckpt, weights_only=True)
    assert any(v.dtype == torch.float16 for v in raw.values())
    assert all(p.dtype == torch.float32 for p in edgesam.parameters())


def test_ddp_prefix_and_missing_num_batches_tracked(tmp_path, edgesam):
    sd = {f"module.{k}": v for k, v in edgesam.state_dict().items() if not k.endswith("num_batches_tracked")}
    torch.save(sd, tmp_path / "ddp.pth")
    assert _same(EdgeSAM.from_checkpoint(tmp_path / "ddp.pth"), edgesam)


def test_own_save_round_trip(tmp_path, edgesam):
    edgesam.save(tmp_path / "ours.pt", meta={"note": "test"})
    obj = torch.load(tmp_path / "ours.pt", weights_only=True)
    assert obj["format"] == "crackess" and obj["arch"] == "edgesam"
    assert _same(EdgeSAM.from_checkpoint(tmp_path / "ours.pt"), edgesam)
    edgesam.save(tmp_path / "half.pt", half=True)
    assert (tmp_path / "half.pt").stat().st_size < (tmp_path / "ours.pt").stat().st_size * 0.6


def test_upsample_mode_is_remembered(tmp_path, edgesam_ckpt):
    m = EdgeSAM.from_checkpoint(edgesam_ckpt, upsample_mode="bilinear")
    assert m.image_encoder.upsample_mode == "bilinear"
    m.save(tmp_path / "bl.pt")
    assert EdgeSAM.from_checkpoint(tmp_path / "bl.pt").image_encoder.upsample_mode == "bilinear"


def test_model_is_trainable_after_loading(edgesam_ckpt):
    m = EdgeSAM.from_checkpoint(edgesam_ckpt)
    assert all(p.requires_grad for p in m.parameters())
    x = torch.randn(1, 256, 64, 64, requires_grad=True)
    low, _ = m.decode(x, boxes=torch.tensor([[10.0, 10.0, 500.0, 500.0]]))
    low.mean().backward()
    assert m.mask_decoder.iou_token.weight.grad is not None or m.mask_decoder.mask_tokens.weight.grad is not None
