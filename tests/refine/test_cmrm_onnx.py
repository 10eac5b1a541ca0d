"""The tensor CMRM exports to one static ONNX graph that onnxruntime runs with identical results."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from .graphs import CMRM_IO, CMRMPointsGraph
from crackess.export.graphs import FORBIDDEN_OPS, export_onnx, graph_op_types
from crackess.export.trt_ops import check_trt_compatible


@pytest.mark.parametrize("unrolled", [False, True])
def test_cmrm_points_export_matches_pytorch(tmp_path, mask_pairs, unrolled):
    """Both forms of the connected-component rounds: one Loop that stops when stable (the
    default), and a fixed count unrolled (no control flow at all)."""
    import cv2

    pairs = mask_pairs[:3]
    m = torch.from_numpy(np.stack([cv2.resize(a.astype(np.uint8), (64, 64)) for a, _, _ in pairs])).float()[:, None]
    m2 = torch.from_numpy(np.stack([cv2.resize(b.astype(np.uint8), (64, 64)) for _, b, _ in pairs])).float()[:, None]
    k = torch.tensor([0, 1, 0])
    graph = CMRMPointsGraph(points=4, capacity=8, cc_rounds=8, unrolled=unrolled)
    path = export_onnx(graph, (m, m2, k), tmp_path / "cmrm.onnx", *CMRM_IO)
    model = onnx.load(path)
    onnx.checker.check_model(model, full_check=True)
    ops = graph_op_types(path)
    allowed = set() if unrolled else {"Loop", "NonZero"}      # the Loop runs only the maps still changing
    assert not set(ops) & ((FORBIDDEN_OPS - allowed) | {"ScatterND", "ScatterElements", "Trilu"}), ops
    assert ops.get("Loop", 0) == (0 if unrolled else 2)      # the erosion's kernel rows, the labelling rounds
    assert check_trt_compatible(path) == []
    size = (tmp_path / "cmrm.onnx").stat().st_size
    print(f"CMRM graph: {sum(ops.values())} nodes, {size / 1e6:.2f} MB")
    assert size < 5e6
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    outs = sess.run(None, {"m": m.numpy(), "m2": m2.numpy(), "kernel_index": k.numpy()})
    ref = graph(m, m2, k)
    for o, r in zip(outs, ref):
        assert np.array_equal(o, r.numpy())
    # and a different input through the same graph
    m3 = torch.flip(m, dims=[3])
    outs = sess.run(None, {"m": m3.numpy(), "m2": m2.numpy(), "kernel_index": k.numpy()})
    ref = graph(m3, m2, k)
    assert all(np.array_equal(o, r.numpy()) for o, r in zip(outs, ref))


def test_a_graph_traced_on_blank_masks_gives_the_points_of_real_ones(tmp_path, mask_pairs):
    """Pipeline graphs are traced on a blank frame. The exporter lets a value carried into an
    ONNX Loop stand for the Loop's result wherever it is used; the starting labels the root
    test reads after the rounds once came back as the final ones, but only in graphs traced on
    maps the rounds do not change. Real masks, 256 px, with a batch size other than the trace's."""
    from crackess.refine.engines import extract_prompts_opencv

    pairs = mask_pairs[:5]
    m = torch.from_numpy(np.stack([a for a, _, _ in pairs])).float()[:, None]
    m2 = torch.from_numpy(np.stack([b for _, b, _ in pairs])).float()[:, None]
    k = torch.tensor([0, 1, 0, 3, 0])
    blank = torch.zeros(2, 1, *m.shape[-2:])
    dyn = {name: {0: "crops"} for name in CMRM_IO[0]}
    path = export_onnx(CMRMPointsGraph(points=4), (blank, blank, torch.tensor([0, 0])), tmp_path / "blank.onnx",
                       *CMRM_IO, dynamic_axes=dyn)
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    points, labels, _ = sess.run(None, {"m": m.numpy(), "m2": m2.numpy(), "kernel_index": k.numpy()})
    ref = extract_prompts_opencv(m > 0.5, m2 > 0.5, k, 4)
    assert (ref.labels >= 0).sum() >= 10                       # the maps do give points
    assert np.array_equal(labels, ref.labels.float().numpy())
    assert np.array_equal(points, ref.points.numpy())


def test_connected_component_rounds_hold_no_select(tmp_path, mask_pairs):
    """Each propagation round is Pad, Max, Min, MaxPool and one gather: the masks enter as
    arithmetic, because ONNX Runtime's Where costs several Min ops on CPU. Two more rounds
    therefore add no Where node, and the results stay exact (checked above and here)."""
    import cv2

    pairs = mask_pairs[:2]
    m = torch.from_numpy(np.stack([cv2.resize(a.astype(np.uint8), (64, 64)) for a, _, _ in pairs])).float()[:, None]
    m2 = torch.from_numpy(np.stack([cv2.resize(b.astype(np.uint8), (64, 64)) for _, b, _ in pairs])).float()[:, None]
    k = torch.tensor([0, 1])
    counts = []
    for rounds in (3, 5):
        path = export_onnx(CMRMPointsGraph(points=4, capacity=8, cc_rounds=rounds, unrolled=True), (m, m2, k),
                           tmp_path / f"cmrm{rounds}.onnx", *CMRM_IO)
        counts.append(graph_op_types(path))
    assert counts[0]["Where"] == counts[1]["Where"], (counts[0]["Where"], counts[1]["Where"])
    assert counts[1]["Min"] > counts[0]["Min"]                 # the rounds are there
    sess = ort.InferenceSession(str(tmp_path / "cmrm5.onnx"), providers=["CPUExecutionProvider"])
    outs = sess.run(None, {"m": m.numpy(), "m2": m2.numpy(), "kernel_index": k.numpy()})
    ref = CMRMPointsGraph(points=4, capacity=8, cc_rounds=5, unrolled=True)(m, m2, k)
    assert all(np.array_equal(o, r.numpy()) for o, r in zip(outs, ref))


@pytest.mark.parametrize("size", [96, 336])
def test_the_loop_stops_at_its_cap_like_the_eager_rounds(tmp_path, size):
    """A spiral needs many rounds: with a cap below that, the Loop graph must stop exactly where
    eager code with the same number of rounds stops (the same, still unconverged, labels).
    At 336 x 336 the offset keys would not be exact in float32, and both use the gated scan."""
    import cv2

    from crackess.refine.components import _offset_groups, connected_components

    assert (_offset_groups(size, size) is None) == (size > 320)
    img = np.zeros((size, size), np.uint8)
    t = np.linspace(0, 10 * np.pi, 7 * size)
    c = size // 2
    pts = [(int(c + r * np.cos(a)), int(c + r * np.sin(a))) for a, r in zip(t, np.linspace(2, 0.47 * size, 7 * size))]
    for a, b in zip(pts, pts[1:]):
        cv2.line(img, a, b, 1, 1)
    fg = torch.from_numpy(img > 0)[None]

    class CC(torch.nn.Module):
        def forward(self, x):
            return connected_components(x > 0.5, iterations=2)

    path = export_onnx(CC(), (fg.float(),), tmp_path / "cc.onnx", ["x"], ["labels"])
    assert graph_op_types(path)["Loop"] == 1
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": fg.float().numpy()})[0]
    two = connected_components(fg, iterations=2)
    assert np.array_equal(got, two.numpy())
    assert not torch.equal(two, connected_components(fg))          # two rounds do not finish this one


@pytest.mark.slow
def test_the_cmrm_graph_through_torch_export_matches_pytorch(tmp_path, mask_pairs):
    """The dynamo exporter: the same CMRM sub-graph with its two data-dependent loops written as
    torch ``while_loop`` operators (no TorchScript), ONNX ``Loop`` nodes in the file, the same
    points as eager code, and TensorRT's op list."""
    import cv2

    pairs = mask_pairs[:3]
    m = torch.from_numpy(np.stack([cv2.resize(a.astype(np.uint8), (64, 64)) for a, _, _ in pairs])).float()[:, None]
    m2 = torch.from_numpy(np.stack([cv2.resize(b.astype(np.uint8), (64, 64)) for _, b, _ in pairs])).float()[:, None]
    k = torch.tensor([0, 1, 0])
    graph = CMRMPointsGraph(points=4, capacity=8, cc_rounds=8, unrolled=False)
    path = export_onnx(graph, (m, m2, k), tmp_path / "cmrm.onnx", *CMRM_IO, dynamo=True)
    onnx.checker.check_model(onnx.load(path), full_check=True)
    ops = graph_op_types(path)
    assert ops.get("Loop", 0) == 2 and "If" not in ops, ops
    assert check_trt_compatible(path) == []
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    for mm in (m, torch.flip(m, dims=[3])):
        outs = sess.run(None, {"m": mm.numpy(), "m2": m2.numpy(), "kernel_index": k.numpy()})
        ref = graph(mm, m2, k)
        for o, r in zip(outs, ref):
            assert np.array_equal(o, r.numpy())


def test_the_while_loop_forms_equal_the_eager_loops(mask_pairs, monkeypatch):
    """What the dynamo graphs run, called eagerly: the labelling rounds and the erosion rows."""
    import cv2

    from crackess.refine.components import connected_components
    from crackess.refine.erosion import _rows_while_loop, erode_ellipse, horizontal_radius, _row_thresholds
    from crackess.refine.rounds import label_rounds

    fg = torch.from_numpy(np.stack([cv2.resize(a.astype(np.uint8), (48, 48)) for a, _, _ in mask_pairs[:4]]) > 0)
    size = torch.tensor([3, 7, 11, 31])
    eager = erode_ellipse(fg[:, None].float(), size)[:, 0]
    rad = horizontal_radius(fg, reach=15)
    thr = torch.from_numpy(_row_thresholds(31))[size]
    out = fg & (rad >= thr[:, 15].reshape(-1, 1, 1))
    assert torch.equal(_rows_while_loop(rad, out, thr, torch.div(size.max(), 2, rounding_mode="floor"), 15), eager)
    # the labelling rounds as the dynamo graph runs them (while_loop, every map every round),
    # called eagerly, against the eager loop that runs only the maps still changing
    import crackess.refine.components as comp
    import crackess.refine.rounds as rounds_mod

    expected = connected_components(fg)
    monkeypatch.setattr(comp, "is_exporting", lambda: True)
    monkeypatch.setattr(rounds_mod, "is_dynamo_tracing", lambda: True)
    called = []
    real = rounds_mod.loop_rounds
    monkeypatch.setattr(rounds_mod, "loop_rounds", lambda *a: called.append(1) or real(*a))
    label_rounds.cache_clear()
    try:
        got = connected_components(fg, iterations=64)
    finally:
        label_rounds.cache_clear()
    assert called and torch.equal(got, expected)


def test_eager_cmrm_never_compiles_torchscript(mask_pairs, monkeypatch):
    """torch 2.16 deprecates torch.jit.script and CompilationUnit: the eager tensor engine must not
    need them (only the TorchScript exporter compiles its loops)."""
    import cv2

    from crackess.refine.engines import extract_prompts
    from crackess.refine.rounds import label_rounds

    def refuse(*a, **k):
        raise AssertionError("eager code compiled TorchScript")

    label_rounds.cache_clear()
    monkeypatch.setattr(torch.jit, "CompilationUnit", refuse)
    pairs = mask_pairs[:3]
    m = torch.from_numpy(np.stack([cv2.resize(a.astype(np.uint8), (64, 64)) for a, _, _ in pairs]))[:, None] > 0
    m2 = torch.from_numpy(np.stack([cv2.resize(b.astype(np.uint8), (64, 64)) for _, b, _ in pairs]))[:, None] > 0
    out = extract_prompts(m, m2, torch.tensor([0, 1, 0]), 4)
    assert (out.labels >= 0).any()
    label_rounds.cache_clear()
