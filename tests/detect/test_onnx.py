"""The post-processor exports to a small static ONNX graph and matches in onnxruntime."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from crackess.detect.postprocess import ONNX_INPUT_NAMES, ONNX_OUTPUT_NAMES, YOLOv8Postprocess

from .graphs import PostprocessExport

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

# Data-dependent shapes or control flow would break fixed-shape runtimes.
FORBIDDEN = {"NonZero", "Unique", "Loop", "If", "Scan", "NonMaxSuppression", "Compress"}


def _export(post: YOLOv8Postprocess, raw: torch.Tensor, path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about Python ints taken from shapes
        torch.onnx.export(PostprocessExport(post), (raw,), str(path), dynamo=False, opset_version=17,
                          input_names=list(ONNX_INPUT_NAMES), output_names=list(ONNX_OUTPUT_NAMES))


def _session(path):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def exported(parity, tmp_path_factory):
    post = YOLOv8Postprocess()
    path = tmp_path_factory.mktemp("onnx") / "postprocess.onnx"
    _export(post, parity["batch2_eval_out"], path)
    return post, path


def test_graph_is_static_and_small(exported):
    _, path = exported
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    ops = {n.op_type for n in model.graph.node}
    assert not ops & FORBIDDEN, ops & FORBIDDEN
    size = path.stat().st_size
    print(f"postprocess.onnx: {size} bytes, {len(model.graph.node)} nodes")
    assert size < 200_000  # no folded C×C constants
    outs = {o.name: [d.dim_value for d in o.type.tensor_type.shape.dim] for o in model.graph.output}
    assert outs["boxes"] == [2, 300, 4] and outs["scores"] == [2, 300] and outs["num"] == [2]


def test_onnxruntime_parity_on_fixtures(exported, parity):
    post, path = exported
    sess = _session(path)
    raw = parity["batch2_eval_out"]
    got = sess.run(None, {"raw": raw.numpy()})
    want = post.tensors(raw)
    for name, g, w in zip(ONNX_OUTPUT_NAMES, got, want):
        err = np.abs(g.astype(np.float64) - w.numpy().astype(np.float64)).max()
        print(f"ORT vs torch {name}: max |Δ| {err:.3e}")
        assert err == 0.0, name
    assert got[3].tolist() == [len(d) for d in parity["batch2_dets"]]


def test_onnxruntime_parity_on_other_data(exported):
    post, path = exported
    sess = _session(path)
    g = torch.Generator().manual_seed(3)
    raw = torch.cat([torch.rand(2, 2, 8400, generator=g) * 640, 10 + torch.rand(2, 2, 8400, generator=g) * 100,
                     torch.rand(2, 1, 8400, generator=g) * 0.4], 1)
    got = sess.run(None, {"raw": raw.numpy()})
    want = post.tensors(raw)
    assert got[3].tolist() == want[3].tolist()
    n = int(want[3].max())
    assert n > 50
    np.testing.assert_allclose(got[0], want[0].numpy(), atol=1e-4)
    np.testing.assert_allclose(got[1], want[1].numpy(), atol=1e-6)
