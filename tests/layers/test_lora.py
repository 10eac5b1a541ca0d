"""ConvLoRA: targeting, parameter counts, merge equivalence, gradients, files."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import crackess
from crackess.layers.lora import (
    ConvLoRA,
    inject_conv_lora,
    load_lora_adapters,
    lora_parameter_count,
    merge_conv_lora,
    save_lora_adapters,
    trainable_parameter_count,
    unmerge_conv_lora,
)
from crackess.segment import EdgeSAM


def _randomise_adapters(module, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, ConvLoRA):
                m.lora_B.copy_(torch.randn(m.lora_B.shape, generator=g) * 0.05)


@pytest.fixture()
def encoder():
    torch.manual_seed(0)
    return EdgeSAM().image_encoder.eval()


def test_exactly_the_72_paper_targets(encoder):
    names = inject_conv_lora(encoder, rank=8)
    assert len(names) == 72
    se = [n for n in names if "token_mixer" in n]
    cm = [n for n in names if "channel_mixer" in n]
    assert len(se) == 20 and len(cm) == 52
    se_blocks = sorted({int(n.split(".")[1]) for n in se})
    assert se_blocks == [1, 5, 9, 11, 13, 15, 17, 19, 21, 25]
    assert not any(n.startswith("features.0.") for n in names)
    assert all(isinstance(encoder.get_submodule(n), ConvLoRA) for n in names)
    assert sum(isinstance(m, ConvLoRA) for m in encoder.modules()) == 72


@pytest.mark.parametrize("rank,expected", [(2, 66_400), (4, 132_800), (8, 265_600), (16, 531_200)])
def test_parameter_counts(encoder, rank, expected):
    base = sum(p.numel() for p in encoder.parameters())
    assert base == 5_517_552  # the paper's "total" is the plain encoder
    inject_conv_lora(encoder, rank=rank)
    assert lora_parameter_count(encoder) == expected
    assert trainable_parameter_count(encoder) == expected


def test_train_bn_adds_the_46992_bn_affine_parameters(encoder):
    inject_conv_lora(encoder, rank=8, train_bn=True)
    assert trainable_parameter_count(encoder) == 265_600 + 46_992


def test_base_weights_keep_checkpoint_names_and_load(edgesam_ckpt_path):
    model = EdgeSAM.from_checkpoint(edgesam_ckpt_path)
    before = {k: v.clone() for k, v in model.image_encoder.state_dict().items()}
    inject_conv_lora(model.image_encoder, rank=8)
    after = model.image_encoder.state_dict()
    for k, v in before.items():
        assert k in after and torch.equal(after[k], v), k
    extra = set(after) - set(before)
    assert extra and all(k.endswith(("lora_A", "lora_B")) for k in extra)


def test_zero_init_keeps_outputs_and_only_adapters_get_gradients(encoder):
    x = torch.randn(1, 3, 128, 128)
    with torch.no_grad():
        ref = encoder(x)
    inject_conv_lora(encoder, rank=4)
    with torch.no_grad():
        assert torch.allclose(encoder(x), ref, atol=1e-6)
    encoder.train()
    encoder(x).square().mean().backward()
    for name, p in encoder.named_parameters():
        if name.endswith(("lora_A", "lora_B")):
            assert p.requires_grad
            if name.endswith("lora_B"):
                assert p.grad is not None and p.grad.abs().sum() > 0, name
        else:
            assert not p.requires_grad and p.grad is None, name


def test_merged_equals_unmerged_and_unmerge_restores(encoder):
    base = {k: v.clone() for k, v in encoder.state_dict().items()}
    inject_conv_lora(encoder, rank=8)
    _randomise_adapters(encoder)
    x = torch.randn(2, 3, 128, 128)
    with torch.no_grad():
        unmerged = encoder(x)
        assert merge_conv_lora(encoder) == 72
        merged = encoder(x)
        err = (merged - unmerged).abs().max().item()
        print(f"merged vs unmerged max abs err {err:.2e}")
        assert err <= 1e-4
        assert (merged - EdgeSAM().image_encoder.eval()(x)).abs().max() > 1e-3  # adapters did something
        unmerge_conv_lora(encoder)
        assert (encoder(x) - unmerged).abs().max() <= 1e-4
    sd = encoder.state_dict()
    for k, v in base.items():
        assert torch.allclose(sd[k], v, atol=1e-6), k


def test_strip_gives_the_official_layout_and_fuses(encoder):
    inject_conv_lora(encoder, rank=8)
    _randomise_adapters(encoder, seed=1)
    x = torch.randn(1, 3, 128, 128)
    with torch.no_grad():
        ref = encoder(x)
        merge_conv_lora(encoder, strip=True)
        assert not any(isinstance(m, ConvLoRA) for m in encoder.modules())
        assert len(encoder.state_dict()) == len(EdgeSAM().image_encoder.state_dict())
        assert (encoder(x) - ref).abs().max() <= 1e-4
        encoder.fuse()
        assert (encoder(x) - ref).abs().max() <= 1e-4


def test_fuse_refuses_unmerged_adapters(encoder):
    inject_conv_lora(encoder, rank=2)
    with pytest.raises(RuntimeError, match="merge ConvLoRA"):
        encoder.fuse()


def test_adapter_file_round_trip(tmp_path, encoder):
    inject_conv_lora(encoder, rank=8)
    _randomise_adapters(encoder, seed=2)
    save_lora_adapters(encoder, tmp_path / "adapters.pt")
    size = (tmp_path / "adapters.pt").stat().st_size
    assert size < 1.5e6, size  # 265,600 fp32 values + overhead
    fresh = EdgeSAM().image_encoder.eval()
    fresh.load_state_dict({k: v for k, v in encoder.state_dict().items() if "lora" not in k})
    load_lora_adapters(fresh, tmp_path / "adapters.pt")
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.allclose(fresh(x), encoder(x), atol=1e-6)


def test_full_checkpoint_with_unmerged_and_merged_adapters(tmp_path, edgesam_ckpt_path):
    model = EdgeSAM.from_checkpoint(edgesam_ckpt_path)
    inject_conv_lora(model.image_encoder, rank=4)
    _randomise_adapters(model.image_encoder, seed=3)
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        ref = model.image_encoder(x)
    model.save(tmp_path / "lora_full.pt")
    back = EdgeSAM.from_checkpoint(tmp_path / "lora_full.pt")
    assert lora_parameter_count(back.image_encoder) == 132_800
    merge_conv_lora(model.image_encoder)
    model.save(tmp_path / "merged.pt")
    merged = EdgeSAM.from_checkpoint(tmp_path / "merged.pt")  # plain official layout
    assert lora_parameter_count(merged.image_encoder) == 0
    with torch.no_grad():
        assert (back.image_encoder(x) - ref).abs().max() <= 1e-5
        assert (merged.image_encoder(x) - ref).abs().max() <= 1e-4


def test_bad_arguments(encoder):
    with pytest.raises(crackess.InputError, match="rank"):
        inject_conv_lora(encoder, rank=0)
    with pytest.raises(crackess.InputError, match="unknown ConvLoRA targets"):
        inject_conv_lora(EdgeSAM().image_encoder, targets=("neck",))
    with pytest.raises(crackess.InputError, match="grouped"):
        ConvLoRA.from_conv(nn.Conv2d(8, 8, 3, groups=8))
    inject_conv_lora(encoder, rank=2)
    with pytest.raises(crackess.InputError, match="already"):
        inject_conv_lora(encoder, rank=2)


def test_not_an_adapter_file(tmp_path, edgesam_ckpt_path):
    with pytest.raises(crackess.CheckpointError, match="adapter"):
        load_lora_adapters(EdgeSAM().image_encoder, edgesam_ckpt_path)


def test_a_3x3_conv_merges_too():
    torch.manual_seed(0)
    conv = nn.Conv2d(6, 10, 3, stride=2, padding=1)
    lora = ConvLoRA.from_conv(conv, rank=3)
    with torch.no_grad():
        lora.lora_B.normal_()
    x = torch.randn(2, 6, 17, 17)
    with torch.no_grad():
        a = lora(x)
        lora.merge()
        assert (lora(x) - a).abs().max() <= 1e-5
