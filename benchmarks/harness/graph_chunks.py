"""The ``graph_chunks`` rows of ``crackess bench speed``: the exported graph with its picked tiles in
one batch (``tile_chunk=0``) against a few a turn in a Loop (``export_pipeline``'s default), same
frame, same pipeline.

Each graph runs in an :class:`~.ort_session.OrtWorker` of its own; the two take turns, one call each
a round, the order flipping every round, so a slow spell of the host hits both. Each worker's peak
resident memory is its own process's (the session and its calls), read after the timed calls.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import numpy as np

from crackess.export import export_pipeline

from . import ort_session
from .common import Timing
from .system import make_pipeline


def run(models, frame: np.ndarray, points: int, repeats: int, warmup: int, threads: int,
        chunk: int | None = None) -> dict | None:
    """``{"one_batch": {...}, "chunked": {...}, "chunked_over_one_batch_time": ..., ...}`` for ``frame``;
    ``None`` for a pipeline whose graph has no dynamic tiles (nothing to run in turns)."""
    pipe = make_pipeline(models, points, initial_mask=False)
    if pipe.core.seg_tile <= 0:
        return None
    h, w = frame.shape[:2]
    folder = tempfile.mkdtemp(prefix="crackess-chunks-")
    try:
        reps = {"one_batch": export_pipeline(pipe, os.path.join(folder, "one.onnx"), h, w, tile_chunk=0),
                "chunked": export_pipeline(pipe, os.path.join(folder, "chunked.onnx"), h, w, tile_chunk=chunk)}
        with ort_session.OrtWorker(reps["one_batch"].path, frame, threads) as one, \
                ort_session.OrtWorker(reps["chunked"].path, frame, threads) as chunked:
            workers = {"one_batch": one, "chunked": chunked}
            first = {k: [wk.call() for _ in range(warmup)] for k, wk in workers.items()}
            samples: dict[str, list[float]] = {k: [] for k in workers}
            for r in range(repeats):
                for k in (("one_batch", "chunked") if r % 2 == 0 else ("chunked", "one_batch")):
                    samples[k].append(workers[k].call())
            peaks = {k: wk.peak_mib() for k, wk in workers.items()}
            masks = {k: wk.result()[0] for k, wk in workers.items()}
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    out: dict = {"frame_hw": [h, w], "points": points, "tile_chunk": reps["chunked"].tile_chunk,
                 "protocol": "alternating, each graph in its own process"}
    for k, rep in reps.items():
        out[k] = {**Timing(samples[k], warmup).to_dict(), "first_calls_s": first[k], "peak_mib": peaks[k],
                  "graph_mb": rep.bytes / 1e6}
    out["chunked_over_one_batch_time"] = out["chunked"]["median_s"] / out["one_batch"]["median_s"]
    out["chunked_over_one_batch_peak"] = peaks["chunked"] / peaks["one_batch"]
    out["masks_equal"] = bool(np.array_equal(masks["one_batch"], masks["chunked"]))
    return out


__all__ = ["run"]
