"""The one module loader (crackess.checkpoints.load_module) as EdgeSAM, HRMaskHead and KernelHead use it.

Every module refuses an unknown config key, a bad value and a crackess file of another arch the
same way, and every module follows the same precedence: caller explicit > file > default.
"""

from __future__ import annotations

import pytest
import torch

from crackess import CheckpointError, InputError
from crackess.checkpoints import ConfigField, atomic_save, int_in, load_module, make_checkpoint, resolve_config
from crackess.refine.kernel_head import KernelHead
from crackess.segment import EdgeSAM
from crackess.segment.hr_head import HRMaskHead

# (loader, the arch its files record, a valid config key and value, a bad value for that key)
MODULES = {
    "edgesam": (EdgeSAM.from_checkpoint, "edgesam", "img_size", 64, 48),
    "hr_head": (HRMaskHead.from_checkpoint, "crackess-hr-head", "width", 8, -3),
    "kernel_head": (KernelHead.from_checkpoint, "kernel-head", "input_size", 64, "big"),
}


def _tiny(tmp_path, arch: str, config: dict, name: str = "c.pt"):
    """A crackess file with a one-tensor state dict: the config is refused before any weight is read."""
    path = tmp_path / name
    atomic_save(make_checkpoint(arch, {"w": torch.zeros(2)}, config), path)
    return path


@pytest.fixture(scope="module")
def seg_state():
    torch.manual_seed(0)
    return EdgeSAM(img_size=64).state_dict()


@pytest.mark.parametrize("which", sorted(MODULES))
def test_an_unknown_config_key_is_refused_by_name(tmp_path, which):
    load, arch, key, good, _ = MODULES[which]
    path = _tiny(tmp_path, arch, {key: good, "dropout_rate": 0.1})
    with pytest.raises(CheckpointError, match="unknown config key") as ei:
        load(path)
    assert "'dropout_rate'" in str(ei.value) and path.name in str(ei.value)


@pytest.mark.parametrize("which", sorted(MODULES))
def test_a_bad_config_value_is_refused_naming_key_and_value(tmp_path, which):
    load, arch, key, _, bad = MODULES[which]
    path = _tiny(tmp_path, arch, {key: bad})
    with pytest.raises(CheckpointError) as ei:
        load(path)
    msg = str(ei.value)
    assert f"config {key} must be" in msg and repr(bad) in msg and path.name in msg


@pytest.mark.parametrize("which", sorted(MODULES))
def test_a_file_of_another_arch_is_refused(tmp_path, which):
    load, arch, *_ = MODULES[which]
    path = _tiny(tmp_path, "resnet", {})
    with pytest.raises(CheckpointError) as ei:
        load(path)
    assert "'resnet'" in str(ei.value) and f"not {arch!r}" in str(ei.value) and path.name in str(ei.value)


def test_a_config_that_is_not_a_mapping_is_refused(tmp_path):
    path = tmp_path / "c.pt"
    obj = make_checkpoint("kernel-head", {"w": torch.zeros(2)})
    obj["config"] = [1, 2]
    torch.save(obj, path)
    with pytest.raises(CheckpointError, match="config must be a mapping, got list"):
        KernelHead.from_checkpoint(path)


def test_edgesam_caller_beats_file_beats_default(tmp_path, seg_state):
    atomic_save(make_checkpoint("edgesam", seg_state, {"upsample_mode": "bilinear", "img_size": 64}, half=True),
                tmp_path / "seg.pt")
    torch.save(seg_state, tmp_path / "official.pth")          # the official layout: no config at all

    from_file = EdgeSAM.from_checkpoint(tmp_path / "seg.pt")  # file > default
    assert (from_file.image_encoder.upsample_mode, from_file.img_size) == ("bilinear", 64)
    told = EdgeSAM.from_checkpoint(tmp_path / "seg.pt", upsample_mode="bicubic", img_size=128)   # caller > file
    assert (told.image_encoder.upsample_mode, told.img_size) == ("bicubic", 128)
    default = EdgeSAM.from_checkpoint(tmp_path / "official.pth")                                  # the defaults
    assert (default.image_encoder.upsample_mode, default.img_size) == ("bicubic", 1024)
    told = EdgeSAM.from_checkpoint(tmp_path / "official.pth", upsample_mode="bilinear", img_size=256)
    assert (told.image_encoder.upsample_mode, told.img_size) == ("bilinear", 256)
    # the same rule through from_state_dict, for an object already read
    obj = torch.load(tmp_path / "seg.pt", weights_only=True)
    assert EdgeSAM.from_state_dict(obj, upsample_mode="bicubic").image_encoder.upsample_mode == "bicubic"
    assert EdgeSAM.from_state_dict(obj).image_encoder.upsample_mode == "bilinear"


def test_edgesam_refuses_a_bad_caller_value_as_input_error(tmp_path):
    path = _tiny(tmp_path, "edgesam", {})
    with pytest.raises(InputError, match="upsample_mode must be 'bicubic' or 'bilinear', got 'nearest'"):
        EdgeSAM.from_checkpoint(path, upsample_mode="nearest")
    with pytest.raises(InputError, match="img_size must be a multiple of 32 in \\[32, 4096\\], got 100"):
        EdgeSAM.from_checkpoint(path, img_size=100)


def test_edgesam_checks_the_recorded_lora_settings(tmp_path):
    path = _tiny(tmp_path, "edgesam", {"lora": {"rank": 0, "alpha": None, "targets": ["se"], "train_bn": False}})
    with pytest.raises(CheckpointError, match="config lora must be"):
        EdgeSAM.from_checkpoint(path)
    path = _tiny(tmp_path, "edgesam", {"lora": {"rank": 4, "targets": ["attention"]}}, "t.pt")
    with pytest.raises(CheckpointError, match="'attention'"):
        EdgeSAM.from_checkpoint(path)


def test_kernel_head_file_beats_default_and_the_loader_lets_a_caller_beat_the_file(tmp_path):
    """KernelHead.from_checkpoint takes no config arguments; input_size is the one field a caller
    could override without changing a weight shape, so the rule is checked through load_module."""
    head = KernelHead(input_size=96)
    head.save(tmp_path / "head.pt")
    assert KernelHead.from_checkpoint(tmp_path / "head.pt").input_size == 96             # file > default
    atomic_save(make_checkpoint("kernel-head", head.state_dict(), {"width": 16}), tmp_path / "bare.pt")
    assert KernelHead.from_checkpoint(tmp_path / "bare.pt").input_size == 128             # default
    kw = dict(arch="kernel-head", schema=KernelHead.CONFIG_SCHEMA, build=KernelHead._from_config,
              model_name="KernelHead")
    assert load_module(tmp_path / "head.pt", overrides={"input_size": 64}, **kw).input_size == 64   # caller > file
    assert load_module(tmp_path / "head.pt", overrides={"input_size": None}, **kw).input_size == 96  # None: not given
    with pytest.raises(InputError, match="input_size must be an integer in \\[8, 1024\\], got 4"):
        load_module(tmp_path / "head.pt", overrides={"input_size": 4}, **kw)
    with pytest.raises(InputError, match="no config key 'depth'"):
        load_module(tmp_path / "head.pt", overrides={"depth": 2}, **kw)


def test_hr_head_file_beats_default(tmp_path):
    HRMaskHead(width=8, point_prompt=False).save(tmp_path / "hr.pt")
    back = HRMaskHead.from_checkpoint(tmp_path / "hr.pt")
    assert back.width == 8 and back.point_prompt is None
    sd = HRMaskHead().state_dict()
    atomic_save(make_checkpoint("crackess-hr-head", sd, {}), tmp_path / "bare.pt")       # nothing recorded
    back = HRMaskHead.from_checkpoint(tmp_path / "bare.pt")
    assert back.width == 16 and back.point_prompt is not None
    torch.save(sd, tmp_path / "plain.pt")                                               # a plain state dict
    assert HRMaskHead.from_checkpoint(tmp_path / "plain.pt").width == 16


def test_resolve_config_applies_one_rule():
    schema = (ConfigField("a", int_in(0, 9), "a digit"), ConfigField("b", int_in(0, 9), "a digit"))
    got = resolve_config({"a": 1, "b": 2}, schema, overrides={"a": 7, "b": None}, model_name="M", source="f.pt")
    assert got == {"a": 7, "b": 2}
    assert resolve_config({}, schema, overrides={"b": 3}, model_name="M", source="f.pt") == {"b": 3}
    with pytest.raises(CheckpointError, match="f.pt: config a must be a digit, got True"):
        resolve_config({"a": True}, schema, model_name="M", source="f.pt")
