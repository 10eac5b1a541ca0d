"""Fixed-capacity NMS: the same boxes as upstream's greedy NMS."""

from __future__ import annotations

import pytest
import torch

from crackess import InputError
from crackess.detect import Detections, YOLOv8, YOLOv8Postprocess, detect_image, letterbox_params

KEYS = [("x640", "x640_dets"), ("img480x800_rect", "img480x800_rect_dets_input_px"),
        ("img480x800_square", "img480x800_square_dets_input_px"),
        ("img301x500_rect", "img301x500_rect_dets_input_px"),
        ("img301x500_square", "img301x500_square_dets_input_px")]


def rows(d: Detections, i: int = 0) -> torch.Tensor:
    b, s, l = d.per_image(i)
    return torch.cat([b, s[:, None], l[:, None].float()], 1)


def greedy_nms_reference(raw: torch.Tensor, conf=0.25, iou=0.7, max_det=300) -> torch.Tensor:
    """Plain-Python upstream rule: filter > conf, best class, class offset 7680, greedy IoU > iou."""
    out = []
    for x in raw:
        scores, labels = x[4:].max(0)
        keep = scores > conf
        xywh = x[:4, keep].T
        s, l = scores[keep], labels[keep]
        boxes = torch.cat([xywh[:, :2] - xywh[:, 2:] / 2, xywh[:, :2] + xywh[:, 2:] / 2], 1)
        off = boxes + l[:, None].float() * 7680
        order = torch.argsort(s, descending=True, stable=True).tolist()
        area = ((off[:, 2] - off[:, 0]) * (off[:, 3] - off[:, 1])).tolist()
        ob = off.tolist()
        kept = []
        for i in order:
            ok = True
            for j in kept:
                w = max(0.0, min(ob[i][2], ob[j][2]) - max(ob[i][0], ob[j][0]))
                h = max(0.0, min(ob[i][3], ob[j][3]) - max(ob[i][1], ob[j][1]))
                inter = w * h
                u = area[i] + area[j] - inter
                if u > 0 and inter / u > iou:
                    ok = False
                    break
            if ok:
                kept.append(i)
            if len(kept) == max_det:
                break
        out.append(torch.cat([boxes[kept], s[kept, None], l[kept, None].float()], 1))
    return out


@pytest.mark.parametrize("key,ref_key", KEYS)
def test_same_boxes_as_upstream_on_fixture_outputs(parity, key, ref_key):
    d = YOLOv8Postprocess()(parity[f"{key}_eval_out"])
    ref = parity[ref_key]
    got = rows(d)
    assert got.shape == ref.shape
    err = (got - ref).abs().max().item()
    print(f"{key}: {len(ref)} boxes, max |Δ| {err:.3e}")
    assert err == 0.0
    assert not bool(d.truncated[0])


def test_batch2_fixed_capacity(parity):
    d = YOLOv8Postprocess()(parity["batch2_eval_out"])
    assert d.boxes.shape == (2, 300, 4) and d.scores.shape == (2, 300) and d.labels.shape == (2, 300)
    assert d.num.tolist() == [len(x) for x in parity["batch2_dets"]]
    for i, ref in enumerate(parity["batch2_dets"]):
        assert torch.equal(rows(d, i), ref)
        n = int(d.num[i])
        assert (d.boxes[i, n:] == 0).all() and (d.scores[i, n:] == 0).all() and (d.labels[i, n:] == 0).all()
    assert d.valid.sum().item() == int(d.num.sum())


def test_end_to_end_boxes_from_our_network(ref_model, parity, one_thread):
    """Our network + our NMS vs upstream's outputs, in input and in original pixels."""
    post = YOLOv8Postprocess()
    worst = 0.0
    for key, ref_key in KEYS[1:]:
        x = parity[f"{key}_letterboxed_rgb"].permute(2, 0, 1)[None].float() / 255
        with torch.no_grad():
            d = post(ref_model(x))
        img, mode = key.split("_")
        lb = letterbox_params(parity[f"{img}_rgb"].shape[:2], 640, mode)
        for dd, rk in ((d, ref_key), (d.to_original([lb]), f"{key}_dets")):
            got, ref = rows(dd), parity[rk]
            assert got.shape == ref.shape, key
            err = (got - ref).abs().max().item()
            worst = max(worst, err)
            assert err <= 1e-3, (key, err)
    print(f"end-to-end final boxes: max |Δ| {worst:.3e}")


def test_detect_image_matches_upstream_predictor(yolo_dir, parity, one_thread):
    model = YOLOv8.from_checkpoint(yolo_dir / "yolov8n_ultralytics_ckpt.pt")
    for img in ("img480x800", "img301x500"):
        d = detect_image(model, parity[f"{img}_rgb"].numpy())
        assert d.frame == "original"
        ref = parity[f"{img}_predict_dets"]
        got = rows(d)
        assert got.shape == ref.shape
        err = (got - ref).abs().max().item()
        print(f"{img}: detect_image vs upstream predict: {len(ref)} boxes, max |Δ| {err:.3e}")
        assert err <= 1e-3


def test_matches_plain_greedy_on_dense_multiclass_boxes():
    g = torch.Generator().manual_seed(0)
    a, nc = 600, 3
    c = torch.rand(2, 2, a, generator=g) * 200
    wh = 20 + torch.rand(2, 2, a, generator=g) * 60
    sc = torch.rand(2, nc, a, generator=g)
    raw = torch.cat([c, wh, sc], 1)
    for iou in (0.3, 0.5, 0.7):
        d = YOLOv8Postprocess(conf=0.2, iou=iou, max_det=300)(raw)
        for i, ref in enumerate(greedy_nms_reference(raw, 0.2, iou, 300)):
            got = rows(d, i)
            assert got.shape == ref.shape, (iou, i)
            assert torch.allclose(got, ref)
    agn = YOLOv8Postprocess(conf=0.2, iou=0.5, agnostic=True)(raw)
    assert (agn.num < d.num).all() or (agn.num <= d.num).all()


def test_max_det_and_candidate_cap():
    g = torch.Generator().manual_seed(1)
    a = 400
    cx = torch.arange(a).float() * 50  # far apart: nothing suppresses anything
    raw = torch.stack([cx, torch.full((a,), 10.0), torch.full((a,), 10.0), torch.full((a,), 10.0),
                       0.3 + 0.6 * torch.rand(a, generator=g)])[None]
    d = YOLOv8Postprocess(max_det=100)(raw)
    assert d.num.item() == 100 and not d.truncated.item()
    assert torch.all(d.scores[0, :-1] >= d.scores[0, 1:])
    d = YOLOv8Postprocess(max_det=300, max_candidates=50)(raw)
    assert d.num.item() == 50 and d.truncated.item()  # cut short, and it says so
    ref = greedy_nms_reference(raw)[0]
    assert torch.allclose(rows(d), ref[:50])  # ... but what it keeps is upstream's first 50


def test_conf_is_strict_and_empty_output():
    raw = torch.zeros(1, 5, 64)
    raw[0, 0] = torch.arange(64.0) * 20  # apart, so nothing is suppressed
    raw[0, 2:4] = 10
    raw[0, 4, :3] = torch.tensor([0.25, 0.2500001, 0.9])
    d = YOLOv8Postprocess()(raw)
    assert d.num.item() == 2
    none = YOLOv8Postprocess()(torch.zeros(2, 5, 64))
    assert none.num.tolist() == [0, 0] and none.boxes.abs().sum() == 0 and none.scores.shape == (2, 300)


def test_bad_inputs():
    with pytest.raises(InputError, match="4\\+nc"):
        YOLOv8Postprocess()(torch.zeros(1, 4, 10))
    with pytest.raises(InputError, match="floating"):
        YOLOv8Postprocess()(torch.zeros(1, 5, 10, dtype=torch.long))
    with pytest.raises(InputError, match="anchors"):
        YOLOv8Postprocess()(torch.zeros(1, 5, 0))
    with pytest.raises(InputError, match="conf"):
        YOLOv8Postprocess(conf=1.5)
    with pytest.raises(InputError, match="Letterbox per image"):
        YOLOv8Postprocess()(torch.zeros(2, 5, 10)).to_original([letterbox_params((10, 10))])
