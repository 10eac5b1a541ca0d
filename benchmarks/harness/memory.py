"""``crackess bench memory``: peak resident memory for one 3500 x 2000 image end to end.

Runs in a fresh subprocess so the figure is not inflated by anything the
caller loaded: it reports the peak RSS after importing and loading the
models, and after one pipeline call on a stitched inspection frame, for
each requested variant (``VmHWM`` of ``/proc/self/status`` on Linux, else
``ru_maxrss``; MiB). ``ru_maxrss`` alone is not enough: Linux keeps it across
``exec``, so a probe started by a large process reported that process's peak.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import torch

from crackess.runtime import allocator_state

from .render import Table, text
from .common import PEAK_SOURCE, check_json_path, child_env, describe_machine
from .system import bar_chart_png, finish

FULL = {"hw": (2000, 3500), "points": (0, 4)}
QUICK = {"hw": (400, 700), "points": (4,)}

_CHILD = PEAK_SOURCE + r"""
import json, resource, sys, time
import torch
torch.set_num_threads(int(sys.argv[4]))
if sys.argv[6] == "1":       # the allocator settings of the process that started the probe
    from crackess.runtime import tune_allocator
    tune_allocator()
from benchmarks.harness.system import build_models, make_pipeline, stitched_frame
h, w, points, random_w = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[5] == "1"
models = build_models(random_w)
pipe = make_pipeline(models, points)
frame, gt = stitched_frame(None, (h, w))
after_load = peak_mib()
t = time.perf_counter()
r = pipe(frame)
print(json.dumps({"after_load_mib": after_load, "peak_mib": peak_mib(), "seconds": time.perf_counter() - t,
                  "boxes": int(len(r.boxes)), "frame_hw": [h, w], "points": points}))
"""


def run(quick: bool = False, random_weights: bool = False, threads: int = 2, hw=None, points=None) -> dict:
    cfg = dict(QUICK if quick else FULL)
    h, w = hw or cfg["hw"]
    t0 = time.perf_counter()
    rows = {}
    env = child_env()
    for p in points or cfg["points"]:
        out = subprocess.run([sys.executable, "-c", _CHILD, str(h), str(w), str(p), str(threads),
                              "1" if random_weights else "0", "1" if allocator_state()["tuned"] else "0"],
                             capture_output=True, text=True, env=env)
        if out.returncode != 0:
            raise RuntimeError(f"memory probe failed: {out.stderr.strip().splitlines()[-1:]}")
        rows[str(p)] = json.loads(out.stdout.strip().splitlines()[-1])
    return {"benchmark": "memory", "quick": bool(quick), "weights": "random" if random_weights else "shipped",
            "threads": threads, "variants": rows, "machine": describe_machine(torch.device("cpu")),
            "wall_s": time.perf_counter() - t0}


def tables(rep: dict) -> list[Table]:
    return [Table(f"peak RSS, one image end to end in a fresh process ({rep['weights']} weights)",
                  ["frame", "points", "boxes", "after loading", "peak", "time"],
                  [[f"{r['frame_hw'][0]}x{r['frame_hw'][1]}", p, str(r["boxes"]), f"{r['after_load_mib']:.0f} MiB",
                    f"{r['peak_mib']:.0f} MiB", f"{r['seconds']:.1f} s"] for p, r in rep["variants"].items()], bold=4)]


def table(rep: dict) -> str:
    return text(tables(rep))


def plot(rep: dict, path: str) -> str:
    groups = {f"{p} pts": {"after load": r["after_load_mib"], "peak": r["peak_mib"]} for p, r in rep["variants"].items()}
    return bar_chart_png(path, "peak RSS (MiB), one frame end to end", groups, "MiB")


def run_from_args(args) -> int:
    check_json_path(args.json)
    rep = run(args.quick, args.random_weights, args.threads)
    return finish(args, rep, table, plot)



__all__ = ["run", "table", "tables", "plot", "run_from_args"]
