"""The single-graph export: checker, TensorRT op allow-list, ONNX Runtime parity, fp16, merged LoRA.

One export (the shipped weights plus unmerged ConvLoRA adapters, real val
images resized to 192 x 256, K = 6) is shared by the module; the 2000 x 3500
export is measured by ``crackess bench speed`` (benchmarks/RESULTS.md).
"""

from __future__ import annotations

import shutil
import subprocess
import sys

import cv2
import numpy as np
import onnx
import pytest
import torch

from crackess.data.io import read_image
from crackess.errors import CheckpointError, ImageError, InputError
from crackess.export.graphs import FORBIDDEN_OPS, graph_op_types
from crackess.export.ort import OrtPipeline
from crackess.export.pipeline_graph import PIPELINE_IO, export_pipeline, weights_to_fp16
from crackess.export.trt_ops import TRT_ALLOWED_OPS, check_trt_compatible
from crackess.layers.lora import inject_conv_lora, lora_layers
from crackess.pipeline import Pipeline

from ..threads import single_thread

# exports, training steps or full-frame runs: left out of `make test-fast`
pytestmark = pytest.mark.slow

H, W = 192, 256


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    u = (a | b).sum()
    return 1.0 if u == 0 else float((a & b).sum() / u)


@pytest.fixture(scope="module")
def images(data_dir):
    split = data_dir / "uav_crack_kaggle" / "splits" / "val.txt"
    stems = split.read_text().split()[:2]
    out = []
    for s in stems:
        img = read_image(data_dir / "uav_crack_kaggle" / "images" / f"{s}.jpg")
        out.append(cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA))
    return out


@pytest.fixture(scope="module")
def exported(tmp_path_factory, images):
    """The shipped weights with unmerged ConvLoRA adapters (non-zero B) on top: eager results first, then
    the export (which merges the adapters). Real weights give a detector whose scores have no ties, so
    the graph must keep exactly the eager boxes."""
    with single_thread():
        torch.manual_seed(0)
        base = Pipeline.from_pretrained(points=4)
        seg = base.segmenter
        inject_conv_lora(seg.image_encoder, rank=4)
        with torch.no_grad():
            for _, m in lora_layers(seg.image_encoder):
                m.lora_B.normal_(0, 0.002)
        # the paper's layout here; tests/export/test_tiled_graph.py covers native-scale tiles
        pipe = Pipeline(seg, base.detector, base.kernel_head, points=4, max_boxes=6, conf=base.conf,
                        det_imgsz=base.core.det_imgsz, max_downscale=None, det_tile=0)
        eager = [pipe(img) for img in images]
        path = tmp_path_factory.mktemp("graph") / "pipe.onnx"
        # TorchScript: a tenth of the export time; tests/export/test_tiled_graph.py checks torch.export's
        report = export_pipeline(pipe, path, H, W, exporter="torchscript")
        yield path, report, eager, pipe


def test_report_and_io_names(exported):
    path, report, _, _ = exported
    assert report.path == str(path) and path.stat().st_size == report.bytes
    assert report.tile_chunk == 0 and not report.dynamic_tiles     # no tiles here, so no tile loop
    m = onnx.load(str(path), load_external_data=False)
    assert [i.name for i in m.graph.input] == PIPELINE_IO[0]
    assert [o.name for o in m.graph.output] == PIPELINE_IO[1]
    dims = [d.dim_value for d in m.graph.input[0].type.tensor_type.shape.dim]
    assert dims == [1, 3, H, W]
    onnx.checker.check_model(str(path), full_check=True)
    # no image-sized constant: a folded (H, W) plane per box once made a 2000 x 3500 graph 1 GB
    for init in m.graph.initializer:
        assert tuple(init.dims[-2:]) != (H, W), (init.name, list(init.dims))
    print(report.summary())


def test_ops_are_on_the_tensorrt_allow_list(exported):
    path = exported[0]
    ops = graph_op_types(path)
    assert not set(ops) & FORBIDDEN_OPS
    assert set(ops) <= TRT_ALLOWED_OPS, sorted(set(ops) - TRT_ALLOWED_OPS)
    assert check_trt_compatible(path) == []
    # the whole chain is inside: detector convs, two GridSample (crops, M into the crops), NMS TopK
    assert ops["GridSample"] >= 2 and ops["TopK"] >= 2 and ops["Conv"] > 100


def test_trt_check_flags_what_tensorrt_cannot_build(tmp_path):
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 4, 4])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1, 8, 8])
    z = helper.make_tensor_value_info("z", TensorProto.INT64, [4, 2])
    scales = helper.make_tensor("scales", TensorProto.FLOAT, [4], [1, 1, 2, 2])
    nodes = [helper.make_node("Resize", ["x", "", "scales"], ["y"], mode="cubic"),
             helper.make_node("Unique", ["x"], ["z"])]
    g = helper.make_graph(nodes, "bad", [x], [y, z], [scales])
    p = tmp_path / "bad.onnx"
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 16)]), str(p))
    problems = check_trt_compatible(p)
    assert any("cubic" in s for s in problems) and any("Unique" in s for s in problems)


def test_onnxruntime_matches_pytorch_with_merged_lora(exported, images):
    """Eager results were taken with unmerged adapters; the graph has them merged."""
    path, _, eager, _ = exported
    ort_pipe = OrtPipeline(path)
    assert ort_pipe.point_rows == "boxes" == eager[0].point_rows        # the paper's layout: a row per box
    total = 0
    for img, ref in zip(images, eager):
        raw = ort_pipe.run_raw(img)
        n = int(raw["num_boxes"][0])
        total += n
        assert n == len(ref.boxes)
        assert np.abs(raw["boxes"][:n] - ref.boxes).max() < 1e-2
        assert np.abs(raw["scores"][:n] - ref.scores).max() < 1e-4
        assert np.array_equal(raw["point_labels"][:n], ref.point_labels)
        assert np.abs(raw["points"][:n] - ref.points).max() < 0.5
        m = raw["mask"][0, 0] > 0.5
        iou = _iou(m, ref.mask)
        print(f"ORT vs eager: {n} boxes, mask IoU {iou:.5f} over {int(ref.mask.sum())} px")
        assert iou >= 0.99
        res = ort_pipe(img)
        assert np.array_equal(res.mask, m) and len(res.cracks) == len(
            [c for c in res.cracks if c.area_px >= ort_pipe.min_crack_area])
    assert total > 0 and sum(int(r.mask.sum()) for r in eager) > 0


def test_the_graph_matches_eager_on_each_device(exported, images, device):
    """The exported graph (onnxruntime, CPU) against the eager pipeline on ``device``: on a GPU
    that is the tensor CMRM engine, which ``cmrm_engine="auto"`` picks there."""
    path, _, eager, pipe = exported
    if device.type == "cpu":
        results = eager
    else:
        cfg = pipe.config
        on_dev = Pipeline(pipe.segmenter, pipe.detector, pipe.kernel_head, points=cfg.points, max_boxes=cfg.max_boxes,
                          conf=cfg.conf, det_imgsz=cfg.det_imgsz, max_downscale=None, det_tile=0, device=device)
        assert on_dev.active_cmrm_engine == "tensor"
        results = [on_dev(img) for img in images]
    ort_pipe = OrtPipeline(path)
    for img, ref in zip(images, results):
        raw = ort_pipe.run_raw(img)
        n = int(raw["num_boxes"][0])
        assert n == len(ref.boxes)
        assert np.array_equal(raw["point_labels"][:n], ref.point_labels)
        assert _iou(raw["mask"][0, 0] > 0.5, ref.mask) >= 0.99


def test_fp16_weights_run_and_halve_the_file(exported, images, tmp_path):
    path, report, eager, _ = exported
    p16 = tmp_path / "pipe16.onnx"
    shutil.copy(path, p16)
    n = weights_to_fp16(p16)
    assert n > 100
    onnx.checker.check_model(str(p16), full_check=True)
    assert p16.stat().st_size < 0.6 * report.bytes
    assert check_trt_compatible(p16) == []
    out16 = OrtPipeline(p16).run_raw(images[0])
    out32 = OrtPipeline(path).run_raw(images[0])
    iou = _iou(out16["mask"][0, 0] > 0.5, out32["mask"][0, 0] > 0.5)
    print(f"fp16 weights vs fp32: mask IoU {iou:.4f}")
    assert iou >= 0.9


def test_ort_pipeline_rejects_wrong_sizes_and_other_graphs(exported, images, tmp_path):
    path = exported[0]
    pipe = OrtPipeline(path)
    big = cv2.resize(images[0], (W * 2, H * 2))
    with pytest.raises(ImageError, match="192x256"):
        pipe(big)
    res = OrtPipeline(path, resize=True)(big)
    assert res.mask.shape == big.shape[:2]
    with pytest.raises(CheckpointError):
        OrtPipeline(tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a graph")
    with pytest.raises(CheckpointError):
        OrtPipeline(junk)
    with pytest.raises(ImageError):
        pipe(np.zeros((H, W), np.float64) - 1)


def test_ort_pipeline_leaves_the_memory_pattern_off_unless_asked(exported, images):
    # a pattern planned from one frame's tile batch is replayed on the next (bench speed's
    # ort_session rows: a 13-23 s second call at 2000 x 3500 with it on)
    path = exported[0]
    off, on = OrtPipeline(path), OrtPipeline(path, mem_pattern=True)
    assert off.session.get_session_options().enable_mem_pattern is False
    assert on.session.get_session_options().enable_mem_pattern is True
    for img in images + images[::-1]:           # the same outputs, call after call, either way
        a, b = off.run_raw(img), on.run_raw(img)
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    with pytest.raises(InputError, match="mem_pattern"):
        OrtPipeline(path, mem_pattern="no")


def test_ort_pipeline_refuses_providers_this_build_lacks(exported):
    # onnxruntime itself only warns and runs on the CPU: a CUDA timing would silently be a CPU one
    import onnxruntime as ort

    path = exported[0]
    with pytest.raises(InputError, match="no NoSuchExecutionProvider.*CPUExecutionProvider"):
        OrtPipeline(path, providers=["NoSuchExecutionProvider", "CPUExecutionProvider"])
    for bad in ("CPUExecutionProvider", [], [None]):
        with pytest.raises(InputError, match="providers must be a non-empty list"):
            OrtPipeline(path, providers=bad)
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        with pytest.raises(InputError, match="install onnxruntime-gpu"):
            OrtPipeline(path, providers=["CUDAExecutionProvider", "CPUExecutionProvider"])
    got = OrtPipeline(path, providers=["CPUExecutionProvider"]).session.get_providers()
    assert got == ["CPUExecutionProvider"]


def test_export_argument_errors(exported, tmp_path):
    pipe = exported[3]
    with pytest.raises(InputError, match="height"):
        export_pipeline(pipe, tmp_path / "a.onnx", 0, W)
    with pytest.raises(InputError, match="points"):
        export_pipeline(pipe, tmp_path / "a.onnx", H, W, points=3)
    with pytest.raises(InputError, match=".onnx"):
        export_pipeline(pipe, tmp_path / "a.txt", H, W)
    with pytest.raises(InputError, match="detector"):
        export_pipeline(Pipeline(pipe.segmenter, None), tmp_path / "a.onnx", H, W)
    with pytest.raises(InputError, match="cc_loop"):
        export_pipeline(pipe, tmp_path / "a.onnx", H, W, cc_loop="yes")
    for bad in (-1, 257, 2.0, "4", True):
        with pytest.raises(InputError, match="tile_chunk"):
            export_pipeline(pipe, tmp_path / "a.onnx", H, W, tile_chunk=bad)
    # this pipeline has no tiles (the paper's layout): nothing to run in turns, so asking is an error
    with pytest.raises(InputError, match="tile_chunk needs a graph with dynamic tiles"):
        export_pipeline(pipe, tmp_path / "a.onnx", H, W, tile_chunk=2)
    with pytest.raises(InputError, match="exporter must be one of"):
        export_pipeline(pipe, tmp_path / "a.onnx", H, W, exporter="onnx")
    for bad in (12, 22, True, 17.0):
        with pytest.raises(InputError, match="opset must be an int in"):
            export_pipeline(pipe, tmp_path / "a.onnx", H, W, opset=bad, exporter="torchscript")
    # the default exporter (torch.export) writes opset 18 or later; TorchScript's goes lower
    with pytest.raises(InputError, match="the dynamo exporter writes opset 18 or later"):
        export_pipeline(pipe, tmp_path / "a.onnx", H, W, opset=17)
    assert not list(tmp_path.iterdir())


def test_export_cli_knows_the_unrolled_rounds_flag():
    from crackess.cli.main import build_parser

    args = build_parser().parse_args(["export", "onnx", "--out", "g.onnx", "--height", "64", "--width", "64",
                                      "--unrolled-cc"])
    assert args.unrolled_cc and not args.static_tiles
    # the CLI keeps the tiles in one batch unless asked: its TensorRT check refuses nested loops
    assert args.tile_chunk == 0
    args = build_parser().parse_args(["export", "onnx", "--out", "g.onnx", "--height", "64", "--width", "64",
                                      "--tile-chunk", "4"])
    assert args.tile_chunk == 4


@pytest.mark.parametrize("flags,match", [(["--mm-per-px", "0.5"], "mm-per-px"), (["--device", "cuda"], "device")])
def test_export_cli_refuses_flags_the_graph_ignores(tmp_path, capsys, flags, match):
    from crackess.cli.main import main

    out = tmp_path / "g.onnx"
    rc = main(["export", "onnx", "--out", str(out), "--height", "64", "--width", "64", *flags])
    assert rc != 0 and match in capsys.readouterr().err and not out.exists()


def test_ort_runner_needs_no_torch():
    code = ("import sys; import crackess.export.ort as o; from crackess.pipeline import CrackResult; "
            "assert 'torch' not in sys.modules, 'torch was imported'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
