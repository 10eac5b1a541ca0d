"""``crackess weights pack/info``: small fp16 files that load back; bad input is a clear error."""

from __future__ import annotations

import torch

from crackess.cli.main import main
from crackess.detect import YOLOv8
from crackess.pipeline import Pipeline
from crackess.refine.kernel_head import KernelHead
from crackess.segment import EdgeSAM
from crackess.checkpoints import atomic_save, make_checkpoint, read_checkpoint


def test_pack_writes_fp16_files_that_load(tmp_path):
    torch.manual_seed(0)
    seg, det, head = EdgeSAM(img_size=64), YOLOv8(scale="n", nc=1), KernelHead()
    seg.save(tmp_path / "seg.pt", meta={"epoch": 3, "data": "/somewhere/train"})
    atomic_save(make_checkpoint("yolov8", det.state_dict(), det.config, {"ap50": 0.1}), tmp_path / "det.pt")
    head.save(tmp_path / "kh.pt")
    from crackess.segment.hr_head import HRMaskHead

    HRMaskHead().save(tmp_path / "hr.pt")
    out = tmp_path / "pack"
    assert main(["weights", "pack", "--segmenter", str(tmp_path / "seg.pt"), "--detector", str(tmp_path / "det.pt"),
                 "--kernel-head", str(tmp_path / "kh.pt"), "--hr-head", str(tmp_path / "hr.pt"), "--conf", "0.07",
                 "--tile", "96", "--mask-threshold", "0.5", "--out", str(out)]) == 0
    s, d = read_checkpoint(out / "segmenter.pt"), read_checkpoint(out / "detector.pt")
    assert s["config"]["upsample_mode"] == "bilinear" and s["meta"] == {"epoch": 3}   # the path is dropped
    assert d["meta"]["conf"] == 0.07 and d["meta"]["tile"] == 96
    assert all(v.dtype == torch.float16 for v in s["state_dict"].values() if v.is_floating_point())
    pipe = Pipeline.from_pretrained(points=4, weights_dir=out)
    assert pipe.conf == 0.07 and pipe.kernel_head is not None and pipe.segmenter.img_size == 64
    assert pipe.hr_head is not None and pipe.det_tile == 96 and pipe.mask_threshold == 0.5
    assert main(["weights", "info", str(out)]) == 0


def test_pack_missing_file_is_a_clear_error(tmp_path, capsys):
    rc = main(["weights", "pack", "--segmenter", str(tmp_path / "nope.pt"), "--detector", str(tmp_path / "x.pt"),
               "--out", str(tmp_path / "o")])
    assert rc == 1 and "nope.pt" in capsys.readouterr().err


import pytest  # noqa: E402


@pytest.mark.parametrize("flags,word", [
    (["--tile", "16"], "--tile"), (["--tile", "100000"], "--tile"), (["--conf", "1.5"], "--conf"),
    (["--conf", "nan"], "--conf"), (["--mask-threshold", "50", "--hr-head", "HR"], "--mask-threshold"),
    (["--mask-threshold", "nan", "--hr-head", "HR"], "--mask-threshold"),
    (["--mask-threshold", "0.5"], "--hr-head"),            # stored with the head: alone it would be lost
])
def test_pack_refuses_bad_settings_before_writing(tmp_path, capsys, flags, word):
    from crackess.segment.hr_head import HRMaskHead

    EdgeSAM(img_size=64).save(tmp_path / "seg.pt")
    det = YOLOv8(scale="n", nc=1)
    atomic_save(make_checkpoint("yolov8", det.state_dict(), det.config, {}), tmp_path / "det.pt")
    HRMaskHead().save(tmp_path / "hr.pt")
    flags = [str(tmp_path / "hr.pt") if f == "HR" else f for f in flags]
    out = tmp_path / "pack"
    rc = main(["weights", "pack", "--segmenter", str(tmp_path / "seg.pt"), "--detector", str(tmp_path / "det.pt"),
               "--out", str(out), *flags])
    assert rc == 1 and word in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


def test_pack_into_a_folder_of_an_earlier_pack_leaves_no_file_of_it(tmp_path, capsys):
    from crackess.segment.hr_head import HRMaskHead

    EdgeSAM(img_size=64).save(tmp_path / "seg.pt")
    det = YOLOv8(scale="n", nc=1)
    atomic_save(make_checkpoint("yolov8", det.state_dict(), det.config, {}), tmp_path / "det.pt")
    KernelHead().save(tmp_path / "kh.pt")
    HRMaskHead().save(tmp_path / "hr.pt")
    out = tmp_path / "pack"
    base = ["weights", "pack", "--segmenter", str(tmp_path / "seg.pt"), "--detector", str(tmp_path / "det.pt"),
            "--out", str(out)]
    assert main([*base, "--kernel-head", str(tmp_path / "kh.pt"), "--hr-head", str(tmp_path / "hr.pt")]) == 0
    (out / "mask_score.pt").write_bytes(b"an earlier pack's score head")
    (out / "MODEL_CARD.md").write_text("kept")
    capsys.readouterr()
    assert main([*base, "--hr-head", str(tmp_path / "hr.pt")]) == 0      # this pack has no kernel head
    assert "removed" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["MODEL_CARD.md", "detector.pt", "hr_head.pt", "segmenter.pt"]
    pipe = Pipeline.from_pretrained(points=4, weights_dir=out)
    assert pipe.kernel_head is None and pipe.mask_score is None and pipe.hr_head is not None
