"""bf16 autocast for the segmenter: refused where the hardware lacks it, close to fp32 where it runs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import crackess
from crackess.pipeline import precision as prec
from crackess.segment import EdgeSAM


@pytest.fixture(scope="module")
def seg():
    torch.manual_seed(0)
    return EdgeSAM(img_size=128).eval()


@pytest.mark.parametrize("bad", ["fp16", "BF16", "", None, 16])
def test_unknown_precisions_are_refused(seg, bad):
    with pytest.raises(crackess.InputError, match="precision must be one of 'fp32', 'bf16'"):
        crackess.Pipeline(seg, points=0, precision=bad)


def test_bf16_is_refused_on_a_cpu_without_native_bf16(seg, monkeypatch):
    monkeypatch.setattr(prec, "_cpu_flags", lambda: frozenset({"avx2", "avx512f"}))
    with pytest.raises(crackess.InputError, match="AVX512-BF16, AMX-BF16 or Arm BF16"):
        crackess.Pipeline(seg, points=0, precision="bf16")
    monkeypatch.setattr(prec, "_cpu_flags", lambda: None)
    with pytest.raises(crackess.InputError, match="cannot read the CPU's features"):
        crackess.Pipeline(seg, points=0, precision="bf16")
    monkeypatch.setattr(prec, "_cpu_flags", lambda: frozenset({"fp", "asimd", "bf16"}))   # an Arm CPU with BF16
    assert crackess.Pipeline(seg, points=0, precision="bf16").precision == "bf16"


def test_cpu_flags_are_read_from_cpuinfo():
    flags = prec._cpu_flags()
    assert flags is None or isinstance(flags, frozenset)
    assert prec.cpu_has_bf16() == bool(flags and flags & {"avx512_bf16", "amx_bf16", "bf16"})


def test_bf16_segments_like_fp32_and_returns_fp32_masks(seg, data_dir):
    if not prec.cpu_has_bf16():
        with pytest.raises(crackess.InputError, match="bf16"):
            crackess.Pipeline(seg, points=2, precision="bf16")
        return
    import cv2

    img = cv2.cvtColor(cv2.imread(str(sorted((data_dir / "crack500_448" / "images").glob("*.jpg"))[0])),
                       cv2.COLOR_BGR2RGB)
    boxes = np.array([[40, 40, 400, 400], [100, 20, 300, 440]], np.float32)
    out = {}
    for p in ("fp32", "bf16"):
        pipe = crackess.Pipeline(seg, points=2, precision=p)
        image = torch.from_numpy(img.astype(np.float32)).permute(2, 0, 1)[None]
        with torch.inference_mode():
            segd = pipe.core.segment(image, torch.from_numpy(boxes))
            logits = pipe.core.paste(segd, img.shape[:2], refined=False)
        assert logits.dtype == torch.float32 and segd.tile_final.dtype == torch.float32
        out[p] = logits
    diff = (out["bf16"] - out["fp32"]).abs()
    assert 0 < float(diff.max())                      # bf16 did run
    a, b = out["fp32"] > 0, out["bf16"] > 0
    agree = float((a == b).float().mean())
    assert agree > 0.98, agree


def test_bad_devices_get_a_typed_error(seg):
    with pytest.raises(crackess.InputError, match="device must be cpu, cuda or cuda:N, got 'banana'"):
        crackess.Pipeline(seg, points=0, device="banana")
    if not torch.cuda.is_available():
        with pytest.raises(crackess.InputError, match="sees no CUDA device"):
            crackess.Pipeline(seg, points=0, device="cuda")


def test_export_refuses_bf16(tmp_path, capsys):
    from crackess.cli.main import main

    seg_path = tmp_path / "seg.pt"
    torch.manual_seed(0)
    EdgeSAM(img_size=128).save(seg_path, half=True)
    rc = main(["export", "onnx", "--out", str(tmp_path / "g.onnx"), "--height", "64", "--width", "64",
               "--segmenter", str(seg_path), "--precision", "bf16", "--points", "0"])
    assert rc != 0 and not (tmp_path / "g.onnx").exists()
    assert "exported graph is fp32" in capsys.readouterr().err


def test_bf16_stores_the_inference_weights_in_bf16_and_leaves_the_callers_modules(seg):
    if not prec.cpu_has_bf16():
        pytest.skip("this CPU has no native bf16 (the refusal is tested above)")
    from crackess.detect import YOLOv8

    torch.manual_seed(0)
    det = YOLOv8("n", nc=1).eval()
    pipe = crackess.Pipeline(seg, det, points=2, precision="bf16", det_imgsz=128, max_downscale=None)
    assert {p.dtype for p in pipe.core.segmenter.parameters()} == {torch.bfloat16}
    assert {p.dtype for p in pipe.core.detector.parameters()} == {torch.bfloat16}
    assert {p.dtype for p in seg.parameters()} == {p.dtype for p in det.parameters()} == {torch.float32}
    img = (np.random.default_rng(0).random((96, 128, 3)) * 255).astype(np.uint8)
    res = pipe(img)                                   # detector and segmenter both run on bf16 weights
    assert res.mask.dtype == bool and res.mask.shape == (96, 128)
    assert pipe.with_config(precision="fp32").core.detector.model[0].conv.weight.dtype == torch.float32


def test_bf16_on_a_gpu_follows_its_compute_capability(monkeypatch):
    # read from the asked-for device; emulated bf16 (before compute capability 8.0) is refused
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    seen = []

    def capability(dev):
        seen.append(torch.device(dev))
        return {0: (7, 5), 1: (9, 0)}[torch.device(dev).index or 0]

    monkeypatch.setattr(torch.cuda, "get_device_capability", capability)
    ok, why = prec.bf16_support("cuda:0")
    assert not ok and "compute capability 7.5" in why and "emulated" in why
    ok, why = prec.bf16_support("cuda:1")
    assert ok and "9.0" in why
    assert seen == [torch.device("cuda:0"), torch.device("cuda:1")]
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert prec.bf16_support("cuda") == (False, "this torch build sees no CUDA device")
