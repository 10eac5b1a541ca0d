"""YOLOv8 network: state-dict layout and raw-output parity with the upstream fixture."""

from __future__ import annotations

import pytest
import torch

from crackess import InputError
from crackess.detect import HeadOutput, YOLOv8, make_anchors
from crackess.detect.model import SCALES, scale_from_stem_channels

from .helpers import tol_excess

LETTERBOXED = ["img480x800_rect", "img480x800_square", "img301x500_rect", "img301x500_square"]


def _keys_txt(yolo_dir):
    rows = []
    for line in (yolo_dir / "keys.txt").read_text().splitlines():
        name, rest = line.split(" ", 1)
        shape, dtype = rest.rsplit(" ", 1)
        rows.append((name, shape, dtype))
    return rows


def test_keys_and_shapes_match_keys_txt(yolo_dir):
    sd = YOLOv8("n", 1).state_dict()
    rows = _keys_txt(yolo_dir)
    assert len(rows) == 355
    assert list(sd) == [r[0] for r in rows]  # same names, same order
    for name, shape, dtype in rows:
        assert str(tuple(sd[name].shape)) == shape, name
        assert str(sd[name].dtype).replace("torch.", "") == dtype, name


def test_batchnorm_settings_and_param_counts():
    m = YOLOv8("n", 1)
    bns = [x for x in m.modules() if isinstance(x, torch.nn.BatchNorm2d)]
    assert bns and all(b.eps == 1e-3 and b.momentum == 0.03 for b in bns)
    assert sum(p.numel() for p in m.parameters()) == 3_011_043
    assert sum(p.numel() for p in YOLOv8("s", 1).parameters()) == 11_135_987
    assert torch.equal(m.detect.dfl.conv.weight.flatten(), torch.arange(16.0))
    assert m.stride.tolist() == [8.0, 16.0, 32.0]


@pytest.mark.parametrize("scale", list(SCALES))
def test_every_scale_builds_with_its_stem_width(scale):
    m = YOLOv8(scale, nc=3)
    sd = m.state_dict()
    assert scale_from_stem_channels(sd["model.0.conv.weight"].shape[0]) == scale
    assert sd["model.22.cv3.0.2.weight"].shape[0] == 3
    assert m.names == {0: "class0", 1: "class1", 2: "class2"}


def test_x640_raw_output_parity(ref_model, parity, one_thread):
    with torch.no_grad():
        out = ref_model(parity["x640"])
    ref = parity["x640_eval_out"]
    assert out.shape == ref.shape == (1, 5, 8400)
    box_err = (out[:, :4] - ref[:, :4]).abs().max().item()
    score_err = (out[:, 4:] - ref[:, 4:]).abs().max().item()
    print(f"x640 raw: max |Δbox| {box_err:.3e} px, max |Δscore| {score_err:.3e}")
    assert tol_excess(out, ref) <= 0


@pytest.mark.parametrize("key", LETTERBOXED)
def test_letterboxed_raw_output_parity(ref_model, parity, key, one_thread):
    x = parity[f"{key}_letterboxed_rgb"].permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        out = ref_model(x)
    ref = parity[f"{key}_eval_out"]
    assert out.shape == ref.shape
    print(f"{key} raw: max |Δbox| {(out[:, :4] - ref[:, :4]).abs().max():.3e} px, "
          f"max |Δscore| {(out[:, 4:] - ref[:, 4:]).abs().max():.3e}")
    assert tol_excess(out, ref) <= 0


def test_batch_of_two(ref_model, parity, one_thread):
    x = torch.cat([parity["x640"], parity["img480x800_square_letterboxed_rgb"].permute(2, 0, 1)[None].float() / 255])
    with torch.no_grad():
        out = ref_model(x)
    ref = parity["batch2_eval_out"]
    box_err = (out[:, :4] - ref[:, :4]).abs().max().item()
    score_err = (out[:, 4:] - ref[:, 4:]).abs().max().item()
    print(f"batch2 raw: max |Δbox| {box_err:.3e} px, max |Δscore| {score_err:.3e}")
    # upstream's own batch-2 vs batch-1 spread is 2.4e-4 px (fixture note)
    assert box_err <= 1e-3 and score_err <= 1e-5


def test_anchors_match_fixture(parity):
    a, s = make_anchors([(80, 80), (40, 40), (20, 20)])
    assert torch.equal(a, parity["x640_anchors_grid"])
    assert torch.equal(s, parity["x640_anchor_strides"])


def test_train_mode_returns_head_output(ref_model):
    m = YOLOv8("n", 2).train()
    out = m(torch.rand(2, 3, 64, 96))
    assert isinstance(out, HeadOutput)
    a = 8 * 12 + 4 * 6 + 2 * 3
    assert out.box_logits.shape == (2, 64, a) and out.cls_logits.shape == (2, 2, a)
    assert out.anchors.shape == (a, 2) and out.strides.shape == (a, 1)
    assert out.feat_hw == [(8, 12), (4, 6), (2, 3)] and out.input_hw == (64, 96)


@pytest.mark.parametrize("shape", [(1, 3, 100, 640), (1, 3, 640, 650), (1, 1, 64, 64), (3, 64, 64)])
def test_bad_input_shapes_raise_input_error(ref_model, shape):
    with pytest.raises(InputError, match="multiples of 32|\\(B, 3, H, W\\)"):
        ref_model(torch.rand(*shape))


def test_bad_input_types(ref_model):
    with pytest.raises(InputError, match="float"):
        ref_model(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))
    with pytest.raises(InputError, match="torch.Tensor"):
        ref_model([[0.0]])
    with pytest.raises(InputError, match="scale"):
        YOLOv8("q")
    with pytest.raises(InputError, match="nc"):
        YOLOv8("n", 0)


def test_the_inference_copy_folds_batchnorm_and_keeps_the_outputs(ref_model, parity, one_thread):
    fast = ref_model.inference_copy()
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in ref_model.modules()) == 57      # the original kept
    assert fast.model[0].conv.weight.is_contiguous(memory_format=torch.channels_last)
    x = torch.rand(2, 3, 160, 224, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a, b = ref_model.eval()(x), fast(x)
        c = fast(x.contiguous(memory_format=torch.channels_last))
    assert a.shape == b.shape and torch.allclose(b, c, atol=1e-4)
    assert float((a[:, :4] - b[:, :4]).abs().max()) < 1e-2          # box coordinates, input pixels
    assert float((a[:, 4:] - b[:, 4:]).abs().max()) < 1e-4          # class scores
