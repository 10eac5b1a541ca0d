"""The ``ort_session`` rows of ``crackess bench speed``: the exported graph's first calls with
ONNX Runtime's memory pattern on (its default) and off (:class:`crackess.export.OrtPipeline`'s).

The pattern is planned from one call's tensor sizes and replayed on the next. The graph's tile
batch depends on where the boxes are, so on an inspection-sized frame the second call paid for
a plan that did not fit. That shows in the first calls and in peak memory, which steady-state
timings after warm-up never see, and peak memory only in a process of its own: each side runs
in fresh subprocesses, taken in turns (on, off, on, ...), on the same saved frame.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from typing import Any

import numpy as np

from .common import child_env

_CHILD = r"""
import json, resource, sys, time
import numpy as np
from crackess.export.ort import OrtPipeline
path, frame_path, pattern, threads, calls = (sys.argv[1], sys.argv[2], sys.argv[3] == "1", int(sys.argv[4]),
                                             int(sys.argv[5]))
frame = np.load(frame_path)
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t = time.perf_counter()
pipe = OrtPipeline(path, threads=threads, mem_pattern=pattern)
session_s = time.perf_counter() - t
times = []
for _ in range(calls):
    t = time.perf_counter()
    pipe.run_raw(frame)
    times.append(time.perf_counter() - t)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"session_s": session_s, "calls_s": times, "peak_mib": peak / 1024,
                  "peak_over_start_mib": (peak - rss0) / 1024}))
"""


def run(graph: str | os.PathLike, frame: np.ndarray, threads: int, pairs: int = 1, calls: int = 5) -> dict[str, Any]:
    """``{"on": {...}, "off": {...}, ...}``: per side the seconds of each of the first ``calls``
    calls (the fastest pair's, by total), the session's load seconds and peak resident memory;
    ``second_call_on_over_off`` and ``peak_on_over_off`` compare them."""
    folder = os.path.dirname(os.path.abspath(graph))
    frame_path = os.path.join(folder, "ort_session_frame.npy")
    np.save(frame_path, np.ascontiguousarray(frame))
    env = child_env()
    rows: dict[str, list[dict]] = {"on": [], "off": []}
    try:
        for _ in range(pairs):
            for side in ("on", "off"):
                args = [sys.executable, "-c", _CHILD, os.fspath(graph), frame_path, "1" if side == "on" else "0",
                        str(threads), str(calls)]
                out = subprocess.run(args, capture_output=True, text=True, env=env)
                if out.returncode != 0:
                    raise RuntimeError(f"ort_session probe failed: {out.stderr.strip().splitlines()[-1:]}")
                rows[side].append(json.loads(out.stdout.strip().splitlines()[-1]))
    finally:
        os.unlink(frame_path)
    best = {s: min(v, key=lambda r: sum(r["calls_s"])) for s, v in rows.items()}
    rep: dict[str, Any] = {"frame_hw": list(frame.shape[:2]), "pairs": pairs, "calls": calls, **best}
    if calls >= 2:
        rep["second_call_on_over_off"] = best["on"]["calls_s"][1] / best["off"]["calls_s"][1]
    rep["last_call_on_over_off"] = best["on"]["calls_s"][-1] / best["off"]["calls_s"][-1]
    rep["peak_on_over_off"] = best["on"]["peak_mib"] / best["off"]["peak_mib"]
    return rep


def table_lines(rep: dict) -> list[str]:
    h, w = rep["frame_hw"]
    lines = [f"  ORT memory pattern on (ONNX Runtime's default) / off (OrtPipeline's), {h}x{w}, 0 points, "
             f"fresh processes, first {rep['calls']} calls:"]
    for side in ("on", "off"):
        r = rep[side]
        calls = ", ".join(f"{t:.2f}" for t in r["calls_s"])
        lines.append(f"    {side:>3}: calls {calls} s; peak {r['peak_mib']:.0f} MiB")
    if "second_call_on_over_off" in rep:
        lines.append(f"    second call {rep['second_call_on_over_off']:.2f}x, last call "
                     f"{rep['last_call_on_over_off']:.2f}x, peak memory {rep['peak_on_over_off']:.2f}x")
    return lines


__all__ = ["run", "table_lines"]
