"""CMRM's own decoder: a copy changes nothing, a trained one changes only the refined masks, it
trains apart from the segmenter, packs, loads and exports."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crackess import Pipeline
from crackess.data.boxes import gt_box_prompts
from crackess.data.io import read_image, read_mask
from crackess.detect import YOLOv8
from crackess.errors import InputError
from crackess.refine import RefineDecoder
from crackess.segment import EdgeSAM
from crackess.segment.hr_head import HRMaskHead


@pytest.fixture(scope="module")
def frame(data_dir):
    stem = (data_dir / "crack500_448" / "splits" / "val.txt").read_text().split()[0]
    img = read_image(next((data_dir / "crack500_448" / "images").glob(f"{stem}.*")))
    gt = read_mask(next((data_dir / "crack500_448" / "masks").glob(f"{stem}.*")))
    return img, gt_box_prompts(gt)


def _models():
    torch.manual_seed(0)
    seg = EdgeSAM(img_size=64).eval()
    head = HRMaskHead().eval()
    with torch.no_grad():
        head.out.weight.normal_(0, 0.05)     # a head that does something
    return seg, head


def _nudged(seg):
    rd = RefineDecoder.from_segmenter(seg)
    with torch.no_grad():
        for p in rd.mask_decoder.output_hypernetworks_mlps.parameters():
            p.add_(torch.randn_like(p) * 0.5)
    return rd


def test_a_copy_of_the_segmenters_decoder_changes_nothing(frame, one_thread):
    img, boxes = frame
    seg, head = _models()
    base = Pipeline(seg, points=4, hr_head=head, max_downscale=1.0)
    same = Pipeline(seg, points=4, hr_head=head, max_downscale=1.0, refine_decoder=RefineDecoder.from_segmenter(seg))
    a, b = base(img, boxes=boxes), same(img, boxes=boxes)
    assert np.array_equal(a.mask, b.mask) and np.array_equal(a.point_labels, b.point_labels)
    assert (a.point_labels >= 0).any()


def test_a_trained_refine_decoder_moves_only_the_refined_masks(frame, one_thread):
    img, boxes = frame
    seg, head = _models()
    rd = _nudged(seg)
    for points in (0, 4):
        base = Pipeline(seg, points=points, hr_head=head)(img, boxes=boxes)
        other = Pipeline(seg, points=points, hr_head=head, refine_decoder=rd)(img, boxes=boxes)
        # the masks before CMRM, and every mask without it, are the segmenter's own
        assert np.array_equal(base.initial_mask, other.initial_mask)
        assert np.array_equal(base.mask, other.mask) == (points == 0)
    with pytest.raises(InputError, match="RefineDecoder"):
        Pipeline(seg, points=4, refine_decoder=seg)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="px inputs"):
        Pipeline(EdgeSAM(img_size=128), points=4, refine_decoder=rd)


def test_pack_and_load_with_a_refine_decoder(tmp_path, one_thread):
    from crackess.cli.main import main

    seg, head = _models()
    rd = _nudged(seg)
    det = YOLOv8(scale="n", nc=1, names={0: "crack"}, imgsz=320).eval()
    for name, m in (("seg", seg), ("det", det), ("hr", head), ("rd", rd)):
        m.save(tmp_path / f"{name}.pt")
    assert main(["weights", "pack", "--segmenter", str(tmp_path / "seg.pt"), "--detector", str(tmp_path / "det.pt"),
                 "--hr-head", str(tmp_path / "hr.pt"), "--refine-decoder", str(tmp_path / "rd.pt"),
                 "--out", str(tmp_path / "w")]) == 0
    pipe = Pipeline.from_pretrained(points=4, weights_dir=tmp_path / "w", det_tile=224, conf=0.01)
    assert pipe.refine_decoder is not None
    packed = pipe.refine_decoder.state_dict()
    for k, v in rd.state_dict().items():
        assert torch.allclose(packed[k], v, atol=2e-3, rtol=1e-3), k           # stored fp16


@pytest.mark.slow
def test_the_exported_graph_runs_the_refine_decoder(data_dir, tmp_path, one_thread):
    """On the shipped weights (random ones give masks too large for the graph's bounded component
    rounds), with a refine decoder that differs from the segmenter's: ORT equals eager."""
    from crackess.export import export_pipeline
    from crackess.export.ort import OrtPipeline

    torch.manual_seed(1)
    shipped = Pipeline.from_pretrained(points=4)
    d = data_dir / "crack500_448"
    for stem in (d / "splits" / "val.txt").read_text().split()[:20]:
        img = read_image(next((d / "images").glob(f"{stem}.*")))
        if len(shipped(img).boxes):
            break
    rd = RefineDecoder.from_segmenter(shipped.segmenter)
    with torch.no_grad():
        for p in rd.mask_decoder.output_hypernetworks_mlps.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    pipe = Pipeline(shipped.segmenter, shipped.detector, shipped.kernel_head, config=shipped.config,
                    hr_head=shipped.hr_head, mask_score=shipped.mask_score, refine_decoder=rd)
    eager, plain = pipe(img), shipped(img)
    assert (eager.point_labels >= 0).any() and not np.array_equal(eager.mask, plain.mask)
    h, w = img.shape[:2]
    export_pipeline(pipe, tmp_path / "g.onnx", h, w, exporter="torchscript")
    got = OrtPipeline(tmp_path / "g.onnx")(img)
    union = (got.mask | eager.mask).sum()
    assert union > 0 and (got.mask & eager.mask).sum() / union >= 0.99
