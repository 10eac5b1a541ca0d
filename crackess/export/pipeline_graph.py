"""The whole chain, detector -> segmenter -> CMRM -> paste-back, as one ONNX graph.

Input ``image``: float32 ``(1, 3, H, W)``, RGB on the 0..255 scale, for one
fixed ``H x W`` chosen at export. Its inputs and outputs are static; inside, the
native-scale layout runs only the tiles that hold a box (a data-dependent batch) unless
``dynamic_tiles=False``. Outputs (``K`` = ``max_boxes``, ``P`` =
``points``):

========================  ======================  ==========================================
name                      shape, dtype            meaning
========================  ======================  ==========================================
``mask``                  (1, 1, H, W) float32    crack probability; ``> 0.5`` is crack
``boxes``                 (K, 4) float32          XYXY original pixels, zeros in unused rows
``scores``                (K,) float32            detector confidence, descending, 0 unused
``num_boxes``             (1,) int32              valid rows (they come first)
``points``                (K, P, 2) float32       CMRM prompts, original pixels
``point_labels``          (K, P) int32            1 positive, 0 negative, -1 unused
``point_rows``            (K,) int32              1 on the rows an eager call returns
``mask_scores``           (K,) float32            each box's mask-quality score, -1 when none ran
``box_kept``              (K,) int32              1 on the valid boxes whose masks are kept
========================  ======================  ==========================================

With native-scale tiles (``Pipeline(max_downscale=...)``, the default), the
prompts belong to the frame's fixed grid of ``N`` segmenter tiles:
``points`` is ``(N, P, 2)`` and ``point_labels`` ``(N, P)``, -1 on tiles
that hold no box, and ``point_rows (N,)`` is 1 on the tiles that hold one: the
rows, in grid order, that the eager pipeline returns. The detector then runs on
its own fixed tile grid too.

Inside: letterbox, YOLOv8, fixed top-K NMS, the full image through the
encoder and all K boxes through the decoder, K ROI crops (GridSample) through
the encoder in one batch, the decoder, CMRM with a fixed number of
connected-component rounds, the second decoder pass and the paste-back at
static size. The graph is traced from :class:`~crackess.pipeline.core.PipelineCore`,
the same code the eager :class:`~crackess.Pipeline` runs.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import helper, numpy_helper
from torch import nn

from .._files import ensure_writable_dir, temp_path
from ..errors import ExportError, InputError
from ..pipeline.chain import Pipeline
from ..pipeline.config import check_graph_limits
from ..pipeline.core import TiledSegmented
from ..refine.rounds import unrolled_cc_rounds
from ..graph.chunks import MARK_DOMAIN, chunked_region
from .chunk_loop import chunk_region
from .graphs import export_onnx, graph_op_types
from .onnx_walk import subgraphs
from .ort import PIPELINE_INPUT, PIPELINE_OUTPUTS, POINT_ROWS_KEY

# Rounds of connected-component propagation in exported graphs. Real crack masks at 256 x 256
# need at most about 11, most 0-4 (docs/cmrm.md). A graph with unrolled rounds pays for all 24 on every
# frame; one with an ONNX Loop stops as soon as a round changes nothing, so its cap can be higher.
EXPORT_CC_ROUNDS = 24
EXPORT_CC_MAX_ROUNDS = 64


PIPELINE_IO = ([PIPELINE_INPUT], list(PIPELINE_OUTPUTS))
#: Tiles a turn that bounds a dynamic-tile graph's memory well on ONNX Runtime (``tile_chunk=``;
#: the TorchScript exporter's), docs/export.md.
TILE_CHUNK = 16
#: The two exporters: ``torch.export``'s (``torch.onnx.export(dynamo=True)`` with ``onnxscript``, the
#: default) and TorchScript's (``dynamo=False``), which only the tile loop (``tile_chunk``) needs.
EXPORTERS = ("dynamo", "torchscript")
FP16_MIN_ELEMENTS = 64  # smaller float32 tensors stay float32 under fp16=True (scalars, shapes)
MAX_SIDE = 16384  # larger frames would need int64 pixel indices everywhere; split them instead


class PipelineGraph(nn.Module):
    """Fixed-size graph of a :class:`~crackess.Pipeline` (which must have a detector).

    Outputs as in the module docstring, in :data:`PIPELINE_IO` order.
    """

    def __init__(self, pipeline, height: int, width: int, core=None):
        super().__init__()
        if pipeline.detector is None:
            raise InputError("the exported graph contains the detector: build the pipeline with one")
        # ``core``: the pipeline's graph core (:meth:`~crackess.Pipeline.graph_core`); default its own
        self.core = pipeline.core if core is None else core
        self.hw = (int(height), int(width))
        self.threshold = float(pipeline.config.mask_threshold)

    def forward(self, image: torch.Tensor):
        core = self.core
        boxes, scores, valid = core.detect(image)
        segd = core.segment(image, boxes, valid if core.seg_tile > 0 else None, scores=scores)
        logits = core.paste(segd, self.hw, valid=valid)
        # shifted so that probability > 0.5 is exactly the eager rule logit > mask_threshold
        mask = torch.sigmoid(logits - self.threshold)[None, None]
        num = valid.to(torch.int32).sum().reshape(1)
        rows = segd.tile_valid if isinstance(segd, TiledSegmented) else valid  # points belong to tiles there
        labels = torch.where(rows[:, None], segd.labels, torch.full_like(segd.labels, -1)).to(torch.int32)
        points = segd.points * rows[:, None, None].to(segd.points.dtype)
        if segd.mask_scores is not None and segd.box_keep is not None:
            mask_scores = torch.where(valid, segd.mask_scores, torch.full_like(segd.mask_scores, -1.0))
            kept = valid & segd.box_keep
        else:
            mask_scores = torch.full_like(scores, -1.0)
            kept = valid
        return (mask, boxes, scores * valid.to(scores.dtype), num, points, labels, rows.to(torch.int32),
                mask_scores, kept.to(torch.int32))


@dataclass
class ExportReport:
    """What :func:`export_pipeline` wrote: file, size, time, graph shape and op counts."""

    path: str
    bytes: int
    seconds: float
    height: int
    width: int
    points: int
    max_boxes: int
    fp16: bool
    nodes: int
    op_counts: dict[str, int] = field(default_factory=dict)
    dynamic_tiles: bool = False
    cc_loop: bool = False
    tile_chunk: int = 0
    exporter: str = "torchscript"
    opset: int = 16

    def _tiles(self) -> str:
        if not self.dynamic_tiles:
            return "static"
        return f"dynamic, {self.tile_chunk} a turn" if self.tile_chunk else "dynamic"

    def summary(self) -> str:
        return (f"{self.path}: {self.bytes / 1e6:.1f} MB, {self.nodes} nodes, {len(self.op_counts)} op types, "
                f"{self.height}x{self.width}, points={self.points}, max_boxes={self.max_boxes}, "
                f"tiles={self._tiles()}, "
                f"components={'none' if not self.points else 'Loop' if self.cc_loop else 'unrolled'}, "
                f"fp16 weights={self.fp16}, "
                f"exported in {self.seconds:.1f} s")


@contextlib.contextmanager
def _export_mode(pipeline, upsample: str, cc_loop: bool):
    """A bounded number of connected-component rounds while tracing (the eager loop runs to
    convergence): one ONNX Loop that stops when nothing changes, or a fixed count unrolled;
    and the encoder's fusion upsampling in a mode TensorRT has."""
    ref, enc = pipeline.refiner, pipeline.core.segmenter.image_encoder   # the pipeline's own inference copy
    old_cc, old_up = ref.cc_iterations, enc.upsample_mode
    ref.cc_iterations = EXPORT_CC_MAX_ROUNDS if cc_loop else EXPORT_CC_ROUNDS
    enc.upsample_mode = upsample
    try:
        with unrolled_cc_rounds(not cc_loop):
            yield
    finally:
        ref.cc_iterations = old_cc
        enc.upsample_mode = old_up


def weights_to_fp16(path: str | os.PathLike, min_elements: int = FP16_MIN_ELEMENTS) -> int:
    """Store the float32 weights of an ONNX file as float16 with a Cast back to float32.

    Halves the file; the arithmetic stays float32, so onnxruntime on a CPU runs
    it, and TensorRT (``--fp16``) chooses the precision of the engine itself.
    Weights a loop body holds itself get their Cast inside that body. Returns the number of
    converted initializers.
    """
    model = onnx.load(os.fspath(path))
    n = _graph_weights_to_fp16(model.graph, min_elements)
    onnx.save(model, os.fspath(path))
    return n


def _graph_weights_to_fp16(graph: onnx.GraphProto, min_elements: int) -> int:
    casts, keep = [], []
    n = 0
    for node in graph.node:
        for sub in subgraphs(node):
            n += _graph_weights_to_fp16(sub, min_elements)
    for init in graph.initializer:
        if init.data_type == onnx.TensorProto.FLOAT and int(np.prod(init.dims)) >= min_elements:
            arr = numpy_helper.to_array(init)
            if np.abs(arr).max(initial=0) > 65000:  # would overflow fp16: keep as is
                keep.append(init)
                continue
            half = numpy_helper.from_array(arr.astype(np.float16), name=init.name + "__fp16")
            keep.append(half)
            casts.append(helper.make_node("Cast", [half.name], [init.name], to=onnx.TensorProto.FLOAT,
                                          name=init.name + "__cast"))
            n += 1
        else:
            keep.append(init)
    del graph.initializer[:]
    graph.initializer.extend(keep)
    nodes = list(graph.node)
    del graph.node[:]
    graph.node.extend(casts + nodes)
    return n


def export_pipeline(pipeline, path: str | os.PathLike, height: int, width: int, *, points: int | None = None,
                    max_boxes: int | None = None, fp16: bool = False, opset: int | None = None,
                    upsample: str = "bilinear", check: bool = True, dynamic_tiles: bool = True,
                    cc_loop: bool | None = None, tile_chunk: int | None = None,
                    exporter: str | None = None) -> ExportReport:
    """Export ``pipeline`` as one ONNX graph for ``height x width`` images.

    Args:
        pipeline: a :class:`~crackess.Pipeline` with a detector. The graph holds its
            inference copy of the segmenter (ConvLoRA merged, conv+BN folded); the caller's
            modules are not changed.
        points: the CMRM variant (0, 2, 4, 6); default: the pipeline's.
        max_boxes: ``K``, the fixed number of detector rows; default: the pipeline's.
        fp16: store weights as float16 (see :func:`weights_to_fp16`).
        opset: 16 by default for the TorchScript exporter: GridSample needs 16, and at 17 LayerNorm
            becomes a LayerNormalization op that TensorRT 8.5 cannot import; 18 (the least it
            takes) for the dynamo exporter, whose loop graphs ONNX's version converter cannot
            take lower.
        upsample: the encoder's fusion upsampling inside the graph. TensorRT's
            Resize has no cubic mode, so the default is ``"bilinear"``; a
            segmenter configured ``"bicubic"`` (the official predictor's mode)
            gives slightly different numbers in the graph than in eager code.
            The shipped weights are configured bilinear, so the two agree.
        check: run ``onnx.checker`` with ``full_check=True``.
        dynamic_tiles: with native-scale tiles, segment only the tiles that hold a detector box
            (NonZero, then a batch of data-dependent size: TensorRT 8.5 or later, ONNX Runtime).
            ``False``: every tile of the grid, static shapes throughout, for runtimes without
            data-dependent shapes (the graph then costs the same on every frame).
        cc_loop: CMRM's connected components as one ONNX ``Loop`` that stops when a round
            changes nothing (at most 64 rounds; real crack masks need up to about 11) and its erosion
            as a ``Loop`` over the rows of the batch's largest kernel, or as 24 unrolled rounds and
            all 31 kernel rows (``False``), which every frame pays for. Default: a Loop in the dynamic
            native-scale graph, unrolled in static graphs and in the paper's layout.
        tile_chunk: with dynamic tiles, run the picked tiles this many at a time in an ONNX ``Loop``
            (:mod:`~crackess.export.chunk_loop`), so that the graph's memory follows the chunk, not
            the number of tiles (:data:`TILE_CHUNK` is a good value for ONNX Runtime on a CPU);
            0 or None (the default) runs them as one batch. The tile loop is the one part that
            needs the TorchScript exporter, so a ``tile_chunk`` picks it.
        exporter: ``"dynamo"`` (``torch.export``; the default) or ``"torchscript"``
            (``torch.onnx.export(dynamo=False)``, deprecated from torch 2.16); default
            ``"torchscript"`` with a ``tile_chunk`` and ``"dynamo"`` without.

    The file is written next to its final name and renamed into place, so a
    crash never leaves a half-written graph at ``path``.

    Example (a minute or two on a CPU; ``crackess export onnx`` is the same from a shell):
        >>> import crackess
        >>> pipe = crackess.Pipeline.from_pretrained(points=4)
        >>> report = export_pipeline(pipe, "crackess_1080p.onnx", 1080, 1920)    # doctest: +SKIP
        >>> crackess.export.OrtPipeline(report.path)(image).mask.shape           # doctest: +SKIP
        (1080, 1920)
    """
    if not isinstance(pipeline, Pipeline):
        raise InputError(f"pipeline must be a crackess.Pipeline, got {type(pipeline).__name__}")
    for name, v in (("height", height), ("width", width)):
        if not isinstance(v, int) or isinstance(v, bool) or not 32 <= v <= MAX_SIDE:
            raise InputError(f"{name} must be an int in [32, {MAX_SIDE}], got {v!r}")
    points, max_boxes = check_graph_limits(pipeline.config.points if points is None else points,
                                           pipeline.config.max_boxes if max_boxes is None else max_boxes)
    if upsample not in ("bilinear", "bicubic"):
        raise InputError(f"upsample must be 'bilinear' or 'bicubic', got {upsample!r}")
    if cc_loop is not None and not isinstance(cc_loop, bool):
        raise InputError(f"cc_loop must be True, False or None, got {cc_loop!r}")
    if tile_chunk is not None and (not isinstance(tile_chunk, int) or isinstance(tile_chunk, bool)
                                   or not 0 <= tile_chunk <= 256):
        raise InputError(f"tile_chunk must be an int in [0, 256] or None, got {tile_chunk!r}")
    path = Path(path)
    if path.suffix != ".onnx":
        raise InputError(f"the output file must end in .onnx, got {path.name!r}")
    ensure_writable_dir(path.parent if str(path.parent) else Path("."))

    # the graph's own pipeline, from the caller's config: CPU, fp32, the tensor CMRM code (the only
    # one a graph can hold), and the final mask only
    cfg = replace(pipeline.config, points=points, max_boxes=max_boxes, device="cpu", precision="fp32",
                  cmrm_engine="tensor", initial_mask=False)
    pipe = Pipeline(pipeline.segmenter, pipeline.detector, pipeline.kernel_head, config=cfg, hr_head=pipeline.hr_head,
                    mask_score=pipeline.mask_score, refine_decoder=pipeline.refine_decoder)
    core = pipe.graph_core(dynamic_tiles=bool(dynamic_tiles))
    dynamic = bool(dynamic_tiles and core.seg_tile > 0)
    if cc_loop is None:
        cc_loop = dynamic
    if tile_chunk and not dynamic:
        raise InputError("tile_chunk needs a graph with dynamic tiles (native-scale tiles, dynamic_tiles=True)")
    if exporter is None:
        exporter = "torchscript" if tile_chunk else "dynamo"
    if exporter not in EXPORTERS:
        raise InputError(f"exporter must be one of {EXPORTERS} or None, got {exporter!r}")
    if opset is None:
        opset = 18 if exporter == "dynamo" else 16
    if isinstance(opset, bool) or not isinstance(opset, int) or not 13 <= opset <= 21:
        raise InputError(f"opset must be an int in [13, 21], got {opset!r}")
    if exporter == "dynamo" and opset < 18:
        raise InputError(f"the dynamo exporter writes opset 18 or later (ONNX's version converter cannot move "
                         f"its Loop graphs lower), got opset={opset}; use the TorchScript exporter for opset {opset}")
    if exporter == "dynamo" and tile_chunk:
        raise InputError("tile_chunk needs the TorchScript exporter (its chunk markers are TorchScript symbolics); "
                         "the dynamo exporter runs the tiles that hold a box as one batch")
    chunk = (tile_chunk or 0) if dynamic else 0
    graph = PipelineGraph(pipe, height, width, core=core).eval()
    example = torch.full((1, 3, height, width), 114.0)
    tmp = temp_path(path)
    t0 = time.perf_counter()
    try:
        with _export_mode(pipe, upsample, bool(cc_loop)), chunked_region(chunk > 0), torch.no_grad():
            export_onnx(graph, (example,), tmp, *PIPELINE_IO, opset=opset,
                        custom_opsets={MARK_DOMAIN: 1} if chunk else None, dynamo=exporter == "dynamo")
        # one load and one save for every rewrite (a 2000 x 3500 4-point graph is 92 MB)
        model = onnx.load(os.fspath(tmp))
        if chunk:
            chunk_region(model, chunk)
        if fp16:
            _graph_weights_to_fp16(model.graph, FP16_MIN_ELEMENTS)
        # what a row of the point outputs belongs to, for the runner's CrackResult.point_rows
        onnx.helper.set_model_props(model, {POINT_ROWS_KEY: "tiles" if core.seg_tile > 0 else "boxes"})
        onnx.save(model, os.fspath(tmp))
        del model
        if check:
            try:
                onnx.checker.check_model(os.fspath(tmp), full_check=True)
            except Exception as e:  # noqa: BLE001 - report as our error
                raise ExportError(f"the exported graph fails onnx.checker: {e}") from e
        os.replace(tmp, path)
    except (ExportError, InputError):
        raise
    except Exception as e:  # noqa: BLE001
        raise ExportError(f"exporting the pipeline failed: {type(e).__name__}: {e}") from e
    finally:
        if tmp.exists():
            tmp.unlink()
    seconds = time.perf_counter() - t0
    ops = graph_op_types(path)
    return ExportReport(os.fspath(path), path.stat().st_size, seconds, height, width, points, max_boxes, fp16,
                        sum(ops.values()), dict(sorted(ops.items())),
                        dynamic_tiles=dynamic, cc_loop=bool(cc_loop and points > 0), tile_chunk=chunk,
                        exporter=exporter, opset=opset)


__all__ = ["PipelineGraph", "export_pipeline", "weights_to_fp16", "ExportReport", "PIPELINE_IO"]
