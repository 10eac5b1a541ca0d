"""The native-scale layout in one graph: sliced detection, a fixed tile grid, CMRM with point maps and the
high-resolution head, against the eager pipeline on the same real image."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from crackess.data.io import read_image
from crackess.errors import InputError
from crackess.export import export_pipeline
from crackess.export.ort import OrtPipeline
from crackess.pipeline import Pipeline
from crackess.segment import HRMaskHead
from crackess.segment.mask_score import MaskScoreHead

from ..threads import single_thread

# exports, training steps or full-frame runs: left out of `make test-fast`
pytestmark = pytest.mark.slow

H, W = 160, 224


@pytest.fixture(scope="module")
def tiled(tmp_path_factory, data_dir):
    with single_thread():
        torch.manual_seed(0)
        # real detector weights: random ones tie their scores, and tied boxes may come out in any order
        base = Pipeline.from_pretrained(points=4)
        head = HRMaskHead().eval()
        with torch.no_grad():      # a head that does something: its zero start would hide a wrong export
            for p in list(head.out.parameters()) + list(head.point_prompt.net[-1].parameters()):
                p.normal_(0, 0.05)
        # 128 px tiles (max_downscale 0.5) on a 160 x 224 frame: a 2 x 2 tile grid; 96 px detector tiles
        score = MaskScoreHead().eval()        # random weights: the graph must reproduce its cut exactly
        pipe = Pipeline(base.segmenter, base.detector, base.kernel_head, points=4, max_boxes=6, conf=base.conf,
                        det_imgsz=base.core.det_imgsz, det_tile=96, max_downscale=0.5, hr_head=head,
                        mask_threshold=0.7, mask_score=score)
        stem = (data_dir / "uav_crack_kaggle" / "splits" / "val.txt").read_text().split()[0]
        img = cv2.resize(read_image(data_dir / "uav_crack_kaggle" / "images" / f"{stem}.jpg"), (W, H),
                         interpolation=cv2.INTER_AREA)
        # a cut between the image's box scores: some boxes are kept and some dropped
        ms = np.sort(pipe(img).mask_scores)
        assert len(ms) >= 2 and ms[0] < ms[-1], ms
        pipe = pipe.with_config(min_mask_score=float((ms[0] + ms[1]) / 2))
        folder = tmp_path_factory.mktemp("tiled")
        # three tiles a turn: the 2 x 2 grid's four tiles take two turns, the second filled with copies
        report = export_pipeline(pipe, folder / "tiled.onnx", H, W, tile_chunk=3)
        # TorchScript here: its exports take a tenth of the time (the dynamo graph is tested below)
        static = export_pipeline(pipe, folder / "static.onnx", H, W, dynamic_tiles=False, exporter="torchscript")
        yield pipe, img, report.path, report, static


@pytest.fixture(scope="module")
def other_chunks(tiled, tmp_path_factory):
    """The same pipeline with its tiles in one batch (``tile_chunk=0``)."""
    pipe = tiled[0]
    folder = tmp_path_factory.mktemp("chunks")
    with single_thread():
        return {0: export_pipeline(pipe, folder / "c0.onnx", H, W, tile_chunk=0, exporter="torchscript")}


@pytest.fixture(scope="module")
def dynamo_graph(tiled, tmp_path_factory):
    """The pipeline at 0 points through ``torch.export`` (the default exporter). CMRM's sub-graph
    through ``torch.export`` is tests/refine's: the exporter takes about a minute more for the
    4-point chain, which ``crackess bench speed`` (its ``graph_exporters`` row) exports whole."""
    pipe = tiled[0].with_config(points=0)
    with single_thread():
        return pipe, export_pipeline(pipe, tmp_path_factory.mktemp("dynamo") / "dynamo.onnx", H, W)


def _frames(img):
    blank = np.full((H, W, 3), 128, np.uint8)
    corner = blank.copy()
    corner[20:60, 20:90] = img[20:60, 20:90]
    return blank, corner, img


def test_tiles_in_turns_give_the_one_batch_graph_results(tiled, other_chunks):
    """Three tiles a turn against the one-batch graph, on frames that need no tile (one runs), some
    tiles (one turn, filled with copies) and all four (two turns). Peak memory is measured by
    ``crackess bench speed``, not here."""
    pipe, img, path, report, _ = tiled
    assert report.tile_chunk == 3 and other_chunks[0].tile_chunk == 0
    one, turns = OrtPipeline(other_chunks[0].path), OrtPipeline(path)
    needed = []
    for frame in _frames(img):
        want, got = one.run_raw(frame), turns.run_raw(frame)
        for k in want:
            assert got[k].shape == want[k].shape and got[k].dtype == want[k].dtype, k
            np.testing.assert_allclose(got[k], want[k], rtol=0, atol=1e-5, err_msg=k)
        needed.append(int((want["point_rows"] > 0).sum()))
    assert needed[0] == 0 and max(needed) > 3, needed       # the real image took both turns


def _eager_probability(pipe, img):
    x = torch.from_numpy(img.astype(np.float32)).permute(2, 0, 1)[None]
    with torch.no_grad():
        boxes, scores, valid = pipe.core.detect(x)
        segd = pipe.core.segment(x, boxes[valid], scores=scores[valid])
        # the graph's probability is shifted so that > 0.5 means logit > mask_threshold
        prob = torch.sigmoid(pipe.core.paste(segd, (H, W)) - pipe.mask_threshold).numpy()
        return prob, boxes[valid].numpy(), segd


@pytest.mark.parametrize("tiles", ["dynamic", "static"])
def test_graph_matches_eager_tile_for_tile(tiled, tiles):
    pipe, img, path, report, static = tiled
    if tiles == "static":
        path = static.path
    prob, boxes, segd = _eager_probability(pipe, img)
    assert segd.tiled and len(boxes) > 0 and len(segd.tiles) > 1
    raw = OrtPipeline(path).run_raw(img)
    n = int(raw["num_boxes"][0])
    assert n == len(boxes) and np.abs(raw["boxes"][:n] - boxes).max() < 1e-2
    got = raw["mask"][0, 0]
    assert got.shape == (H, W)
    assert np.abs(got - prob).max() < 1e-3
    a, b = got > 0.5, prob > 0.5
    assert np.array_equal(pipe(img).mask, b) or (pipe(img).mask != b).mean() < 1e-4
    union = (a | b).sum()
    assert union == 0 or (a & b).sum() / union >= 0.99
    # one point row per tile of the fixed grid; unused tiles are labelled -1
    assert raw["points"].shape[1:] == (4, 2) and raw["point_labels"].shape == raw["points"].shape[:2]
    # the runner returns the rows of the tiles that hold a box, point for point as eager code does
    ref = pipe(img)
    res = OrtPipeline(path)(img)
    assert res.point_rows == ref.point_rows == "tiles" and res.point_regions is None
    # the mask-quality score: the same scores, the same boxes kept and dropped
    assert segd.mask_scores is not None and 0 < int(segd.box_keep.sum()) < n
    np.testing.assert_allclose(raw["mask_scores"][:n], segd.mask_scores.numpy(), atol=1e-4)
    assert np.array_equal(raw["box_kept"][:n].astype(bool), segd.box_keep.numpy())
    assert np.array_equal(res.boxes, ref.boxes) or np.abs(res.boxes - ref.boxes).max() < 1e-2
    assert len(res.dropped_boxes) == len(ref.dropped_boxes) > 0
    np.testing.assert_allclose(res.mask_scores, ref.mask_scores, atol=1e-4)
    assert res.point_labels.shape == ref.point_labels.shape and (ref.point_labels >= 0).sum() > 0
    assert np.array_equal(res.point_labels, ref.point_labels)
    assert np.abs(res.points - ref.points).max() < 0.5


def test_dynamic_tiles_run_only_the_tiles_with_boxes(tiled):
    """A frame where the detector finds nothing, one where it boxes one corner, and the real
    image: the dynamic graph agrees with eager code on each (its batch of tiles changes size)."""
    pipe, img, path, report, static = tiled
    assert report.dynamic_tiles and not static.dynamic_tiles
    assert report.op_counts.get("NonZero", 0) >= 1 and "NonZero" not in static.op_counts
    ort = OrtPipeline(path)
    blank, corner, img = _frames(img)
    seen = set()
    for frame in (blank, corner, img):
        prob, boxes, segd = _eager_probability(pipe, frame)
        raw = ort.run_raw(frame)
        assert int(raw["num_boxes"][0]) == len(boxes)
        got = raw["mask"][0, 0]
        assert np.abs(got - prob).max() < 1e-3
        seen.add(len(segd.tiles))              # eager code ran only the tiles with a box
        # the graph's labels cover the whole grid; a tile without a box has none
        labelled = (raw["point_labels"] >= 0).any(1)
        assert labelled.sum() <= len(segd.tiles)
    assert (ort.run_raw(blank)["mask"] < 0.5).all()
    assert len(seen) >= 2                      # the frames did need different numbers of tiles


def _graphs(graph):
    yield graph
    for node in graph.node:
        for attr in node.attribute:
            if attr.type == attr.GRAPH:
                yield from _graphs(attr.g)


def test_the_tiled_graph_holds_the_head_and_no_frame_sized_constant(tiled, other_chunks):
    import onnx

    _, _, path, report, _ = tiled
    m = onnx.load(str(path))
    convs = 0
    for g in _graphs(m.graph):
        for init in g.initializer:
            assert tuple(init.dims[-2:]) != (H, W), init.name
        # every convolution's weight is a constant of its own graph, the tile loop's body included:
        # ONNX Runtime runs only those in its blocked layout (the head's first fusion convolution once
        # sliced its weight at run time; a body reading its weights from outside ran 1.3-1.5x slower)
        inits = {i.name for i in g.initializer}
        for node in g.node:
            if node.op_type == "Conv":
                assert node.input[1] in inits, node.name
                convs += 1
    loop = next(n for n in m.graph.node if n.op_type == "Loop" and n.name == "chunk_loop/tiles")
    assert sum(n.op_type == "Conv" for n in loop.attribute[0].g.node) > 50     # encoder, head: per tile
    assert convs > 100
    assert report.op_counts.get("Exp", 0) >= 1            # the point maps' Gaussians
    one = other_chunks[0]
    assert one.bytes < 60e6
    # the encoder and decoder run on the whole frame too, so the loop body holds a second copy
    assert one.bytes < report.bytes < 1.9 * one.bytes
    from crackess.export.graphs import FORBIDDEN_OPS, graph_op_types
    from crackess.export.trt_ops import TRT_ALLOWED_OPS, check_trt_compatible

    ops = graph_op_types(one.path)
    # NonZero picks the tiles to segment; one Loop runs the connected-component rounds until stable,
    # one the erosion's kernel rows up to the batch's largest kernel
    assert not set(ops) & (FORBIDDEN_OPS - {"NonZero", "Loop"})
    assert ops["Loop"] == 2 and one.cc_loop
    assert set(ops) <= TRT_ALLOWED_OPS, sorted(set(ops) - TRT_ALLOWED_OPS)
    assert check_trt_compatible(one.path) == []
    # tiles in turns: one more Loop around the tiles, holding the two; TensorRT's check refuses the nesting
    chunked = graph_op_types(path)
    assert chunked["Loop"] == 3 and set(chunked) == set(ops)
    problems = check_trt_compatible(path)
    assert problems and all("nested Loop" in p for p in problems)
    static = tiled[4]                      # --static-tiles: no data-dependent op, the rounds unrolled
    static_ops = graph_op_types(static.path)
    assert not set(static_ops) & FORBIDDEN_OPS and not static.cc_loop
    assert check_trt_compatible(static.path) == []


def test_fp16_weights_reach_the_tile_loop_body(tiled, tmp_path):
    """The loop body's own weights become float16 with their Cast inside the body, and the graph still
    runs and agrees with the float32 one."""
    import shutil

    import onnx

    from crackess.export.pipeline_graph import weights_to_fp16

    _, img, path, _, _ = tiled
    p16 = tmp_path / "tiled16.onnx"
    shutil.copy(path, p16)
    assert weights_to_fp16(p16) > 100
    m = onnx.load(str(p16))
    body = next(n for n in m.graph.node if n.name == "chunk_loop/tiles").attribute[0].g
    halves = [t for t in body.initializer if t.data_type == onnx.TensorProto.FLOAT16]
    casts = {n.input[0] for n in body.node if n.op_type == "Cast"}
    assert len(halves) > 50 and {t.name for t in halves} <= casts
    a = OrtPipeline(p16).run_raw(img)["mask"][0, 0] > 0.5
    b = OrtPipeline(path).run_raw(img)["mask"][0, 0] > 0.5
    assert b.sum() > 0 and (a & b).sum() / (a | b).sum() >= 0.9


def test_the_dynamo_graph_matches_eager_and_keeps_the_checks_and_the_size(tiled, dynamo_graph):
    """``torch.export``'s graph, the default: the eager pipeline's mask, boxes and mask scores on
    the real image and on a blank frame; ``onnx.checker`` passed at export and the TensorRT op
    check passes; its per-node notes (Python stack traces with this machine's paths) are dropped;
    and its file is within 1.1x of the fp32 weights it holds (the TorchScript graph of the same
    pipeline is their size)."""
    import onnx

    from crackess.export.trt_ops import check_trt_compatible

    img = tiled[1]
    pipe, dyn = dynamo_graph
    assert dyn.exporter == "dynamo" and dyn.opset >= 18 and dyn.tile_chunk == 0 and dyn.dynamic_tiles
    assert check_trt_compatible(dyn.path) == []
    ort = OrtPipeline(dyn.path)
    for frame in (img, np.zeros_like(img)):
        prob, boxes, segd = _eager_probability(pipe, frame)
        raw = ort.run_raw(frame)
        n = int(raw["num_boxes"][0])
        assert n == len(boxes) and (n == 0 or np.abs(raw["boxes"][:n] - boxes).max() < 1e-2)
        assert np.abs(raw["mask"][0, 0] - prob).max() < 1e-3
        if n:
            np.testing.assert_allclose(raw["mask_scores"][:n], segd.mask_scores.numpy(), atol=1e-4)
    assert n == 0 and len(boxes) == 0
    notes = [p.key for g in _graphs(onnx.load(dyn.path).graph) for n in g.node for p in n.metadata_props]
    assert notes == []
    mods = [pipe.segmenter, pipe.detector, pipe.hr_head, pipe.mask_score]
    weights = sum(4 * t.numel() for m in mods for t in [*m.parameters(), *m.buffers()] if t.is_floating_point())
    assert dyn.bytes <= 1.1 * weights, (dyn.bytes, weights)


def test_the_tile_loop_asks_for_the_torchscript_exporter(tiled, tmp_path, capsys):
    """A ``tile_chunk`` picks the TorchScript exporter; asking for it with ``torch.export`` is
    refused before any work, naming why (the CLI says the same in one line)."""
    from crackess.cli.main import main

    pipe = tiled[0]
    with pytest.raises(InputError, match="tile_chunk needs the TorchScript exporter"):
        export_pipeline(pipe, tmp_path / "g.onnx", H, W, tile_chunk=2, exporter="dynamo")
    assert tiled[3].exporter == "torchscript" and tiled[3].tile_chunk == 3     # the fixture's tile_chunk=3
    assert main(["export", "onnx", "--out", str(tmp_path / "c.onnx"), "--height", "64", "--width", "64",
                 "--tile-chunk", "4", "--exporter", "dynamo"]) == 1
    assert "tile_chunk needs the TorchScript exporter" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
