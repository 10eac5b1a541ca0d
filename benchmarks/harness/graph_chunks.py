"""Two exported graphs of one pipeline timed against each other, same frame: the ``graph_chunks``
rows of ``crackess bench speed`` (TorchScript exporter, its picked tiles in one batch,
``tile_chunk=0``, against 16 a turn in a Loop) and the ``graph_exporters`` row (that chunked
TorchScript graph against ``torch.export``'s, the default, whose tiles run in one batch).

Each graph runs in an :class:`~.ort_session.OrtWorker` of its own; the two take turns, one call each
a round, the order flipping every round, so a slow spell of the host hits both. Each worker's peak
resident memory is its own process's (the session and its calls), read after the timed calls.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time

import numpy as np

from crackess.export import export_pipeline
from crackess.export.pipeline_graph import TILE_CHUNK

from . import ort_session
from .common import Timing, mask_iou
from .system import make_pipeline


def _pair(pipe, frame: np.ndarray, sides: dict[str, dict], repeats: int, warmup: int, threads: int) -> dict:
    """Export ``pipe`` once per side (``export_pipeline`` keywords) and time the two graphs in turns."""
    h, w = frame.shape[:2]
    a, b = sides
    folder = tempfile.mkdtemp(prefix="crackess-pair-")
    try:
        reps, export_s = {}, {}
        for k, kw in sides.items():
            t0 = time.perf_counter()
            reps[k] = export_pipeline(pipe, os.path.join(folder, f"{k}.onnx"), h, w, **kw)
            export_s[k] = time.perf_counter() - t0
        with ort_session.OrtWorker(reps[a].path, frame, threads) as wa, \
                ort_session.OrtWorker(reps[b].path, frame, threads) as wb:
            workers = {a: wa, b: wb}
            first = {k: [wk.call() for _ in range(warmup)] for k, wk in workers.items()}
            samples: dict[str, list[float]] = {k: [] for k in workers}
            for r in range(repeats):
                for k in ((a, b) if r % 2 == 0 else (b, a)):
                    samples[k].append(workers[k].call())
            peaks = {k: wk.peak_mib() for k, wk in workers.items()}
            masks = {k: wk.result()[0] for k, wk in workers.items()}
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    out: dict = {"frame_hw": [h, w], "protocol": "alternating, each graph in its own process"}
    for k, rep in reps.items():
        out[k] = {**Timing(samples[k], warmup).to_dict(), "first_calls_s": first[k], "peak_mib": peaks[k],
                  "graph_mb": rep.bytes / 1e6, "graph_nodes": rep.nodes, "export_s": export_s[k],
                  "tile_chunk": rep.tile_chunk}
    out["masks_equal"] = bool(np.array_equal(masks[a], masks[b]))
    out["mask_iou"] = mask_iou(masks[a], masks[b])
    return out


def run(models, frame: np.ndarray, points: int, repeats: int, warmup: int, threads: int,
        chunk: int | None = None) -> dict | None:
    """``{"one_batch": {...}, "chunked": {...}, "chunked_over_one_batch_time": ..., ...}`` for ``frame``;
    ``None`` for a pipeline whose graph has no dynamic tiles (nothing to run in turns)."""
    pipe = make_pipeline(models, points, initial_mask=False)
    if pipe.core.seg_tile <= 0:
        return None
    sides = {"one_batch": {"tile_chunk": 0, "exporter": "torchscript"},
             "chunked": {"tile_chunk": chunk or TILE_CHUNK, "exporter": "torchscript"}}
    out = _pair(pipe, frame, sides, repeats, warmup, threads)
    out.update(points=points, tile_chunk=out["chunked"]["tile_chunk"])
    out["chunked_over_one_batch_time"] = out["chunked"]["median_s"] / out["one_batch"]["median_s"]
    out["chunked_over_one_batch_peak"] = out["chunked"]["peak_mib"] / out["one_batch"]["peak_mib"]
    return out


def exporters(models, frame: np.ndarray, points: int, repeats: int, warmup: int, threads: int) -> dict:
    """The TorchScript exporter's graph with its tile loop (16 a turn; the default until the switch)
    against the ``torch.export`` graph (the default, whose tiles run in one batch: the chunk markers
    are TorchScript symbolics), same pipeline and frame: time, file, nodes, export time, and the
    masks' IoU."""
    pipe = make_pipeline(models, points, initial_mask=False)
    out = _pair(pipe, frame, {"torchscript": {"exporter": "torchscript", "tile_chunk": TILE_CHUNK},
                              "dynamo": {"exporter": "dynamo"}}, repeats, warmup, threads)
    out["points"] = points
    out["dynamo_over_torchscript_time"] = out["dynamo"]["median_s"] / out["torchscript"]["median_s"]
    out["dynamo_over_torchscript_file"] = out["dynamo"]["graph_mb"] / out["torchscript"]["graph_mb"]
    return out


__all__ = ["run", "exporters"]
