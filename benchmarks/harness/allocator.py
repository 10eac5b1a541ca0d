"""The ``allocator`` rows of ``crackess bench speed``: survey frames with glibc's default
``malloc`` thresholds against :func:`crackess.runtime.tune_allocator`, side by side in one run.

An allocator setting cannot be undone inside a process (glibc's moving thresholds stop moving
once set), so each side runs in fresh subprocesses, started in turns (untuned, tuned, untuned,
...), each loading the models, warming up on every frame and keeping the fastest of its timed
passes. The report keeps, per precision, the fastest pass of each side, the ratio
untuned / tuned, and the minor page faults a frame (``ru_minflt``), which is what the setting
changes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from typing import Any

from crackess.pipeline.precision import cpu_has_bf16

from .common import child_env

_CHILD = r"""
import json, resource, sys, time
import torch
tune, prec, n_frames, passes, threads, random_w = (sys.argv[1] == "1", sys.argv[2], int(sys.argv[3]),
                                                   int(sys.argv[4]), int(sys.argv[5]), sys.argv[6] == "1")
h, w, data_root, source = int(sys.argv[7]), int(sys.argv[8]), (sys.argv[9] or None), sys.argv[10]
torch.set_num_threads(threads)
from crackess.runtime import allocator_state, tune_allocator
if tune:
    tune_allocator()
from benchmarks.harness.system import build_models, make_pipeline, stitched_frame, survey_frames
if source == "stitched":
    frames = [stitched_frame(data_root, (h, w), seed=i)[0] for i in range(n_frames)]
else:
    frames = survey_frames(n_frames, data_root, (h, w) if h > 0 else None)
pipe = make_pipeline(build_models(random_w), 0, precision=prec, initial_mask=False)
for f in frames:
    pipe(f)
best, faults = float("inf"), []
for _ in range(passes):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    t = time.perf_counter()
    for f in frames:
        pipe(f)
    best = min(best, (time.perf_counter() - t) / len(frames))
    faults.append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / len(frames))
print(json.dumps({"s_per_frame": best, "faults_per_frame": min(faults), "allocator": allocator_state()}))
"""


def run(quick: bool, random_weights: bool, threads: int, data_root=None, pairs: int = 2, frames: int = 3,
        passes: int = 3, hw: tuple[int, int] | None = None, source: str = "survey") -> dict[str, Any]:
    """``{"fp32": {...}, "bf16": {...}}`` (bf16 where the CPU has it; fp32 only for the stitched
    frames): per precision the fastest seconds a frame of each side, ``untuned_over_tuned``, page
    faults a frame and what the tuned side's allocator reported. 0 points,
    ``initial_mask=False``, the shipped defaults otherwise. ``source``: ``"survey"``
    (``nha12d_dev`` frames, ``hw`` or 1920 x 1080) or ``"stitched"`` (inspection-sized frames
    tiled from ``uav_crack_kaggle``, ``hw`` or 2000 x 3500)."""
    if source not in ("survey", "stitched"):
        raise ValueError(f"source must be 'survey' or 'stitched', got {source!r}")
    if quick:
        pairs, frames, passes, hw = 1, 1, 1, hw or ((135, 240) if source == "survey" else (200, 350))
    h, w = hw or ((0, 0) if source == "survey" else (2000, 3500))
    env = child_env()
    precisions = ["fp32"] + (["bf16"] if cpu_has_bf16() and source == "survey" else [])
    rows: dict[str, dict[str, list[dict]]] = {p: {"untuned": [], "tuned": []} for p in precisions}
    for _ in range(pairs):
        for side in ("untuned", "tuned"):
            for prec in precisions:
                args = [sys.executable, "-c", _CHILD, "1" if side == "tuned" else "0", prec, str(frames), str(passes),
                        str(threads), "1" if random_weights else "0", str(h), str(w),
                        "" if data_root is None else os.fspath(data_root), source]
                out = subprocess.run(args, capture_output=True, text=True, env=env)
                if out.returncode != 0:
                    raise RuntimeError(f"allocator probe failed: {out.stderr.strip().splitlines()[-1:]}")
                rows[prec][side].append(json.loads(out.stdout.strip().splitlines()[-1]))
    rep: dict[str, Any] = {"source": source, "pairs": pairs, "frames": frames, "passes": passes,
                           "frame_hw": [h, w] if h else [1080, 1920]}
    for prec, sides in rows.items():
        best = {s: min(r["s_per_frame"] for r in v) for s, v in sides.items()}
        rep[prec] = {"s_per_frame": best, "untuned_over_tuned": best["untuned"] / best["tuned"],
                     "faults_per_frame": {s: min(r["faults_per_frame"] for r in v) for s, v in sides.items()},
                     "tuned_allocator": sides["tuned"][-1]["allocator"]}
    return rep


__all__ = ["run"]
