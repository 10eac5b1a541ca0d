"""The segmenter's parts export to ONNX with only TensorRT-friendly ops and match onnxruntime."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from crackess.export.graphs import FORBIDDEN_OPS, export_onnx, graph_op_types

from .graphs import DECODER_IO, ENCODER_IO, SegmenterDecoderGraph, SegmenterEncoderGraph


def _run(path, feeds):
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(None, {k: v.numpy() for k, v in feeds.items()})


@pytest.mark.parametrize("mode", ["bicubic", "bilinear"])
def test_encoder_export_matches_pytorch(tmp_path, edgesam_ckpt, mode):
    from crackess.segment import EdgeSAM

    m = EdgeSAM.from_checkpoint(edgesam_ckpt, upsample_mode=mode)
    x = torch.randn(1, 3, 256, 256, generator=torch.Generator().manual_seed(0))
    path = export_onnx(SegmenterEncoderGraph(m), (x,), tmp_path / "enc.onnx", *ENCODER_IO)
    onnx.checker.check_model(onnx.load(path), full_check=True)
    ops = graph_op_types(path)
    assert not (set(ops) & FORBIDDEN_OPS), ops
    resize = [n for n in onnx.load(path).graph.node if n.op_type == "Resize"]
    assert len(resize) == 1
    assert {a.name: a for a in resize[0].attribute}["mode"].s.decode() == ("cubic" if mode == "bicubic" else "linear")
    with torch.no_grad():
        ref = m.image_encoder(x).numpy()
    (out,) = _run(path, {"image": x})
    err = np.abs(out - ref).max()
    print(f"encoder ({mode}) ORT vs PyTorch max abs err {err:.2e}")
    assert err <= 1e-4


def test_decoder_export_box_as_points(tmp_path, edgesam, parity):
    emb = parity["image_embeddings"]
    box = parity["box2.boxes"]
    coords = box.reshape(2, 2, 2)
    labels = torch.tensor([[2, 3], [2, 3]], dtype=torch.float32)
    graph = SegmenterDecoderGraph(edgesam)
    with torch.no_grad():
        low, iou = graph(emb, coords, labels)
    # Two corner points labelled 2/3 are exactly the box path.
    assert (low[:, :1] - parity["box2.single.low_res_masks"]).abs().max() <= 1e-4
    assert (low[:, 1:] - parity["box2.multi.low_res_masks"]).abs().max() <= 1e-4

    path = export_onnx(graph, (emb, coords, labels), tmp_path / "dec.onnx", *DECODER_IO,
                       dynamic_axes={"point_coords": {0: "B", 1: "N"}, "point_labels": {0: "B", 1: "N"}})
    ops = graph_op_types(path)
    assert not (set(ops) & (FORBIDDEN_OPS | {"Tile"})), ops
    out_low, out_iou = _run(path, {"image_embeddings": emb, "point_coords": coords, "point_labels": labels})
    assert np.abs(out_low - low.numpy()).max() <= 1e-4
    assert np.abs(out_iou - iou.numpy()).max() <= 1e-5

    # Same graph, other prompt count: points plus padding.
    c2 = torch.tensor([[[400.0, 420.0], [623.5, 310.25], [150.0, 800.0], [0.0, 0.0]]])
    l2 = torch.tensor([[1.0, 0.0, 1.0, -1.0]])
    out_low2, _ = _run(path, {"image_embeddings": emb, "point_coords": c2, "point_labels": l2})
    assert np.abs(out_low2[:, 1:] - parity["pts.multi.low_res_masks"].numpy()).max() <= 1e-4
