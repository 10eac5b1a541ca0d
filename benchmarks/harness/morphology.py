"""``crackess bench morphology``: binary elliptical erosion engines, for speed, memory, exactness and ONNX size.

What is measured
----------------
Erosion of ``(B, 1, S, S)`` binary crack masks (real ground-truth masks,
dilated 5x5 as CMRM's ``M``) by OpenCV's elliptical kernel, for:

* ``kornia-unfold``, ``kornia-convolution``, ``kornia-shift``:
  :func:`kornia.morphology.erosion` with the ellipse as a flat kernel (the
  0/1 ``kernel`` argument, no ``structuring_element``: cells where it is 0
  are left out of the minimum) and the default ``geodesic`` border (pixels
  outside the image never take part, as in OpenCV's default border).
  ``shift`` is what kornia's ``engine="auto"`` picks on the CPU.
* ``conv2d-count``: one ``conv2d`` of the mask with the ellipse counts the
  foreground pixels under the kernel; a pixel survives when the count
  equals the kernel's sum. The border is padded with foreground so that it
  never erodes.
* ``crackess``: :func:`crackess.refine.erosion.erode_ellipse` (row-wise run
  lengths; one comparison per kernel row).

For every engine, batch and kernel size:

* **time**: median and IQR of ``repeats`` calls after ``warmup`` calls;
* **memory**: growth of the peak resident set size (``VmHWM``) during one
  call, in a fresh Python process per cell, over the RSS just before the
  call (the peak is reset first through ``/proc/self/clear_refs`` where the
  kernel allows it). A fresh process is needed because the CPU allocator
  does not return memory predictably, and the peak is per process;
  ``tracemalloc`` does not see torch's allocations at all;
  ``resource.getrusage`` is the fallback where ``/proc`` is missing (it may
  then include the parent's peak, which the report flags);
* **exactness**: pixels that differ from ``cv2.erode`` with the same kernel;
* **ONNX**: ``torch.onnx.export(..., dynamo=False)`` of each engine on a
  ``1 x 1 x 64 x 64`` input, the file size, and whether onnxruntime's output
  equals ``cv2.erode``.

Cells whose predicted working set exceeds ``--max-gib`` are skipped and
reported as such (``unfold`` and ``convolution`` hold ``B * S^2 * k^2``
floats: 4 GiB for ``16 x 256^2`` at ``k = 31``).
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import onnxruntime as ort
import torch
import torch.nn.functional as F
from torch import nn

from crackess.errors import InputError
from crackess.refine.erosion import KERNEL_SIZES, ellipse_kernel, erode_ellipse

from .common import (
    check_json_path,
    check_positive,
    child_env,
    describe_machine,
    fmt_ms,
    format_table,
    load_crack_masks,
    parse_device,
    set_threads,
    synchronize,
    time_call,
    write_json,
)
from .options import ENGINES, MORPHOLOGY_FULL, MORPHOLOGY_QUICK

FULL, QUICK = MORPHOLOGY_FULL, MORPHOLOGY_QUICK
ONNX_SIDE = 64
SLOW_CALL_S = 2.0  # a cell whose warm-up call takes longer gets at most 3 timed repeats


def _ellipse_tensor(size: int, device: torch.device | str = "cpu") -> torch.Tensor:
    return torch.from_numpy(ellipse_kernel(size).astype(np.float32)).to(device)


class Erosion(nn.Module):
    """One engine at one kernel size: ``(B, 1, H, W)`` float 0/1 -> same shape uint8 0/1.

    The module form is what gets exported; the benchmark calls it too, so
    timing, exactness and ONNX all use the same code.
    """

    kernel: torch.Tensor

    def __init__(self, engine: str, size: int):
        super().__init__()
        if engine not in ENGINES:
            raise InputError(f"unknown engine {engine!r}; choose from {', '.join(ENGINES)}")
        if size not in KERNEL_SIZES:
            raise InputError(f"kernel size must be odd in 3..31, got {size}")
        self.engine, self.size = engine, int(size)
        self.register_buffer("kernel", _ellipse_tensor(size), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.engine.startswith("kornia-"):
            try:
                import kornia.morphology  # optional: kornia is the [bench] extra
            except ImportError:
                raise InputError(f"engine {self.engine!r} needs kornia: pip install 'crackess[bench]'") from None
            out = kornia.morphology.erosion(x, self.kernel, engine=self.engine[len("kornia-"):]) > 0.5
        elif self.engine == "conv2d-count":
            r = self.size // 2
            # Foreground padding: a pixel near the border is judged only by the pixels inside the image.
            padded = F.pad(x, (r, r, r, r), value=1.0)
            count = F.conv2d(padded, self.kernel[None, None])
            out = count > float(self.kernel.sum()) - 0.5  # integer counts, exact in float32 below 2**24
        else:
            # A (B,) size tensor: the documented per-map form (one size for every map here).
            out = erode_ellipse(x, torch.full((x.shape[0],), self.size, dtype=torch.long, device=x.device))
        return out.to(torch.uint8)


def predicted_bytes(engine: str, batch: int, side: int, size: int) -> int:
    """Rough working set of one call, to skip cells that would swap a shared machine."""
    px = batch * side * side
    if engine == "kornia-unfold":
        return 4 * px * size * size           # the materialised (B, 1, H, W, k, k) window tensor
    if engine == "kornia-convolution":
        return 3 * 4 * px * size * size       # (B, k^2, H, W) conv output, its non-finite codes, a masked copy
    return 4 * px * 32                         # a few dozen image-sized maps


# ----------------------------------------------------------------------------- memory probe (child process)
def _proc_status_kib(field: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _probe(cfg: dict) -> dict:
    """Runs in a fresh process: peak RSS growth of one call of one engine on one input shape."""
    torch.set_num_threads(1)
    mod = Erosion(cfg["engine"], cfg["kernel"])
    with torch.no_grad():
        mod(torch.ones(1, 1, 32, 32))  # load lazily imported code before the baseline
        g = torch.Generator().manual_seed(0)
        x = (torch.rand(cfg["batch"], 1, cfg["side"], cfg["side"], generator=g) > 0.3).float()
        gc.collect()
        reset = False
        try:
            with open("/proc/self/clear_refs", "w") as fh:
                fh.write("5")  # resets VmHWM to the current RSS (Linux >= 4.0)
            reset = True
        except OSError:
            pass
        rss0 = _proc_status_kib("VmRSS")
        hwm0 = _proc_status_kib("VmHWM")
        ru0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t0 = time.perf_counter()
        y = mod(x)
        dt = time.perf_counter() - t0
        hwm1 = _proc_status_kib("VmHWM")
        ru1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    del y
    if rss0 is not None and hwm1 is not None:
        method = "VmHWM after clear_refs" if reset else "VmHWM (not reset)"
        base = rss0 if reset else max(rss0, hwm0 or 0)
        delta = hwm1 - base
    else:  # pragma: no cover - non-Linux
        method, base, delta = "getrusage ru_maxrss", ru0, ru1 - ru0
    return {"peak_rss_delta_mib": max(delta, 0) / 1024.0, "rss_before_mib": (rss0 or 0) / 1024.0,
            "method": method, "lower_bound": not reset, "call_s": dt}


def measure_memory(engine: str, batch: int, side: int, size: int, timeout: float = 300.0) -> dict:
    """Peak RSS growth of one call, measured in a fresh Python process."""
    env = child_env(OMP_NUM_THREADS="1")
    code = ("import json, sys\nfrom benchmarks.harness.morphology import _probe\n"
            "print('PROBE' + json.dumps(_probe(json.loads(sys.argv[1]))))")
    cfg = {"engine": engine, "batch": batch, "side": side, "kernel": size}
    try:
        out = subprocess.run([sys.executable, "-c", code, json.dumps(cfg)], capture_output=True, text=True,
                             env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"memory probe timed out after {timeout:.0f} s"}
    for line in out.stdout.splitlines():
        if line.startswith("PROBE"):
            return json.loads(line[5:])
    return {"error": (out.stderr.strip().splitlines() or ["no output"])[-1][:300]}


# ----------------------------------------------------------------------------- ONNX
@contextlib.contextmanager
def _quiet_fds():
    """Send file descriptors 1 and 2 to /dev/null for the duration (C++ prints included)."""
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:  # no real descriptors (embedded interpreter): stay loud rather than fail
        yield
        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)


def export_onnx(engine: str, size: int, sample: np.ndarray, folder: Path) -> dict:
    """Export at ``1 x 1 x 64 x 64``, record the file size and check onnxruntime against ``cv2.erode``."""
    mod = Erosion(engine, size).eval()
    x = torch.from_numpy(sample.astype(np.float32))[None, None]
    path = folder / f"{engine}_{size}.onnx"
    t0 = time.perf_counter()
    # The exporter prints the whole graph on failure (from C++, so past sys.stderr) and warns about
    # every traced Python constant; the report keeps the first line of the error instead.
    try:
        with torch.no_grad(), warnings.catch_warnings(), _quiet_fds():
            warnings.simplefilter("ignore")
            torch.onnx.export(mod, (x,), str(path), dynamo=False, opset_version=17, input_names=["mask"],
                              output_names=["eroded"])
    except Exception as exc:  # noqa: BLE001 - an export failure is a result to report, not a crash
        return {"exported": False, "error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:300]}"}
    rep: dict[str, Any] = {"exported": True, "bytes": path.stat().st_size, "export_s": time.perf_counter() - t0}
    try:
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        got = sess.run(None, {"mask": x.numpy()})[0][0, 0] > 0
        want = cv2.erode(sample.astype(np.uint8), ellipse_kernel(size)) > 0
        rep["ort_mismatched_pixels"] = int((got != want).sum())
        rep["ort_exact"] = rep["ort_mismatched_pixels"] == 0
    except Exception as exc:  # noqa: BLE001
        rep["ort_error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:300]}"
    finally:
        path.unlink(missing_ok=True)
    return rep


# ----------------------------------------------------------------------------- the benchmark
def _parse_list(name: str, values, low: int, high: int) -> tuple[int, ...]:
    if not values:
        raise InputError(f"{name} needs at least one value")
    return tuple(check_positive(name, int(v), low, high) for v in values)


def run(quick: bool = False, batches=None, size: int | None = None, kernels=None, engines=None,
        repeats: int | None = None, warmup: int | None = None, memory: bool = True, onnx: bool = True,
        max_gib: float = 3.0, device: str = "cpu", threads: int = 1, seed: int = 0, data_root=None,
        progress: bool = True) -> dict:
    """Run every (engine, batch, kernel) cell and return the report (module docstring)."""
    cfg = dict(QUICK if quick else FULL)
    if batches is not None:
        cfg["batches"] = _parse_list("--batches", batches, 1, 256)
    if size is not None:
        cfg["size"] = check_positive("--size", size, 16, 2048)
    if kernels is not None:
        cfg["kernels"] = _parse_list("--kernels", kernels, 3, 31)
        bad = [k for k in cfg["kernels"] if k not in KERNEL_SIZES]
        if bad:
            raise InputError(f"--kernels must be odd sizes in 3..31, got {bad}")
    if repeats is not None:
        cfg["repeats"] = check_positive("--repeats", repeats, 1, 1000)
    if warmup is not None:
        cfg["warmup"] = check_positive("--warmup", warmup, 0, 100)
    engines = tuple(engines) if engines else ENGINES
    unknown = [e for e in engines if e not in ENGINES]
    if unknown:
        raise InputError(f"unknown engine(s) {unknown}; choose from {', '.join(ENGINES)}")
    if not (max_gib > 0):
        raise InputError(f"--max-gib must be positive, got {max_gib}")
    threads = check_positive("--threads", threads, 1, 1024)
    dev = parse_device(device)
    set_threads(threads)
    say = print if progress else (lambda *a, **k: None)
    # Metadata first: the code version and the machine's load as they were when measuring began.
    machine = describe_machine(dev)
    t_start = time.perf_counter()
    side = cfg["size"]

    crops = load_crack_masks(max(cfg["batches"]), side, seed, data_root)
    dil = np.ones((5, 5), np.uint8)
    masks = np.stack([cv2.dilate(c.mask.astype(np.uint8), dil) for c in crops])  # (N, S, S) uint8 0/1
    cells = []
    # Memory first: the probes are separate processes, but a quiet parent makes their numbers steadier.
    mem = {}
    if memory:
        for e in engines:
            for b in cfg["batches"]:
                for k in cfg["kernels"]:
                    if predicted_bytes(e, b, side, k) > max_gib * 2 ** 30:
                        continue
                    say(f"[morphology] memory {e} B={b} k={k} ...", flush=True)
                    mem[(e, b, k)] = measure_memory(e, b, side, k)
    for e in engines:
        for b in cfg["batches"]:
            x = torch.from_numpy(masks[:b].astype(np.float32))[:, None].to(dev)
            for k in cfg["kernels"]:
                cell = {"engine": e, "batch": b, "size": side, "kernel": k,
                        "predicted_gib": predicted_bytes(e, b, side, k) / 2 ** 30}
                if cell["predicted_gib"] > max_gib:
                    cell["skipped"] = f"predicted working set {cell['predicted_gib']:.1f} GiB > --max-gib {max_gib}"
                    cells.append(cell)
                    continue
                say(f"[morphology] time {e} B={b} k={k} ...", flush=True)
                mod = Erosion(e, k).to(dev)
                with torch.no_grad():
                    t0 = time.perf_counter()
                    y = mod(x)
                    synchronize(dev)
                    first = time.perf_counter() - t0
                    want = np.stack([cv2.erode(m, ellipse_kernel(k)) for m in masks[:b]]) > 0
                    got = y[:, 0].cpu().numpy() > 0
                    mism = int((got != want).sum())
                    reps = min(cfg["repeats"], 3) if first > SLOW_CALL_S else cfg["repeats"]
                    # The exactness call above already warmed the engine once.
                    t = time_call(lambda: mod(x), dev, reps, max(cfg["warmup"] - 1, 0))
                cell.update({"time": t.to_dict(), "mismatched_pixels": mism, "exact": mism == 0,
                             "pixels": int(want.size)})
                if (e, b, k) in mem:
                    cell["memory"] = mem[(e, b, k)]
                cells.append(cell)
            gc.collect()

    onnx_rep = []
    if onnx:
        sample = cv2.resize(masks[0], (ONNX_SIDE, ONNX_SIDE), interpolation=cv2.INTER_NEAREST)
        with tempfile.TemporaryDirectory() as tmp:
            for e in engines:
                for k in cfg["kernels"]:
                    say(f"[morphology] onnx {e} k={k} ...", flush=True)
                    onnx_rep.append({"engine": e, "kernel": k, **export_onnx(e, k, sample, Path(tmp))})

    timed = [c for c in cells if "time" in c]
    report = {
        "benchmark": "morphology",
        "quick": bool(quick),
        "size": side,
        "batches": list(cfg["batches"]),
        "kernels": list(cfg["kernels"]),
        "engines": list(engines),
        "repeats": cfg["repeats"],
        "warmup": cfg["warmup"],
        "threads": threads,
        "seed": seed,
        "max_gib": max_gib,
        "memory_method": "peak RSS (VmHWM) growth during one call, fresh process per cell",
        "all_exact": all(c["exact"] for c in timed),
        "exact_by_engine": {e: all(c["exact"] for c in timed if c["engine"] == e) for e in engines},
        "cells": cells,
        "onnx": onnx_rep,
        "onnx_side": ONNX_SIDE,
        "sources": [f"{c.source}/{c.stem}" for c in crops],
        "machine": machine,
    }
    report["wall_s"] = time.perf_counter() - t_start
    report["machine"]["load_average_at_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return report


def table(report: dict) -> str:
    """The report as text tables (time, memory, exactness; ONNX)."""
    rows = []
    for c in report["cells"]:
        shape = f"{c['batch']}x1x{c['size']}x{c['size']}"
        if "skipped" in c:
            rows.append([c["engine"], shape, c["kernel"], "skipped", "-", "-", c["skipped"]])
            continue
        m = c.get("memory")
        mem = "-" if m is None else (f"{m['peak_rss_delta_mib']:.1f}" if "error" not in m else "error")
        rows.append([c["engine"], shape, c["kernel"], fmt_ms(c["time"]), mem, c["mismatched_pixels"],
                     "yes" if c["exact"] else "NO"])
    meta = report["machine"]
    head = (f"Binary elliptical erosion, device {meta['device']}, {report['threads']} thread(s), "
            f"{report['repeats']} repeats after {report['warmup']} warm-up ({'quick' if report['quick'] else 'full'})\n"
            f"CPU: {meta['cpu_model']} ({meta['cpu_cores_usable']} usable cores, load {meta['load_average_1_5_15']})")
    t1 = format_table(["engine", "input", "k", "ms (med ± IQR/2)", "peak RSS +MiB", "mismatched px", "exact"], rows)
    parts = [head, t1]
    if report["onnx"]:
        orows = []
        for o in report["onnx"]:
            if o["exported"]:
                ok = "yes" if o.get("ort_exact") else ("NO" if "ort_exact" in o else o.get("ort_error", "?"))
                orows.append([o["engine"], o["kernel"], f"{o['bytes'] / 1024:.1f}", ok])
            else:
                err = o["error"] if len(o["error"]) <= 90 else o["error"][:87] + "..."
                orows.append([o["engine"], o["kernel"], "failed", err])
        parts.append(format_table([f"ONNX export (1x1x{report['onnx_side']}^2)", "k", "file KiB",
                                   "onnxruntime == cv2"], orows))
    parts.append(f"all engines exact: {report['all_exact']}")
    return "\n\n".join(parts)


def run_from_args(args) -> int:
    check_json_path(args.json)
    report = run(quick=args.quick, batches=args.batches, size=args.size, kernels=args.kernels, engines=args.engines,
                 repeats=args.repeats, warmup=args.warmup, memory=not args.no_memory, onnx=not args.no_onnx,
                 max_gib=args.max_gib, device=args.device, threads=args.threads, seed=args.seed,
                 data_root=args.data_root)
    print(table(report))
    if args.json:
        write_json(args.json, report)
        print(f"wrote {args.json}")
    return 0

