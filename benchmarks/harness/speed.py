"""``crackess bench speed``: throughput ratios, each pair measured side by side in one run.

* ``cmrm4_over_none``: pipeline throughput with 4-point CMRM over no refinement
  (the paper reports 0.43), ground-truth boxes, same images;
* ``ort_over_eager_runs``: the exported single graph in onnxruntime over the
  eager PyTorch pipeline on the same frame (detector boxes), at 0 and 4
  points, on a real 1920 x 1080 frame and the stitched 2000 x 3500 one; the two sides take
  turns, one call each a round, the graph in a worker process of its own (a live session slowed
  PyTorch calls in the same process; :class:`.ort_session.OrtWorker`); both sides return the same
  :class:`~crackess.pipeline.result.CrackResult` (final mask, boxes, points, measured cracks),
  so the eager pipeline runs with
  ``initial_mask=False`` (the graph returns only the final mask);
  ``ort_over_eager`` is the stitched frame's 4-point row;
* ``tensor_cmrm_over_reference`` and ``cmrm_engine_over_reference`` (the engine
  ``cmrm_engine="auto"`` runs on this device): from ``crackess bench cmrm``
  (point extraction only);
* ``segmenter_over_sam_vit_b``: EdgeSAM (encoder + decoder, 1024 input) over
  SAM ViT-B with the same box prompts, random weights;
* ``boxes``: pipeline time with 1, 4 and 16 boxes around separate cracks of one frame, and
  with 16 boxes jittered around its first crack against that crack's box alone (alternating
  calls);
* ``memory``: peak resident memory of one stitched 2000 x 3500 frame end to end, 4 points,
  in a fresh process (:mod:`.memory`);
* ``graph_chunks``: the same frames' graphs at the most points timed (TorchScript exporter), with the
  picked tiles in one batch (``tile_chunk=0``) against 16 a turn in a Loop: time and each
  graph's peak memory, both graphs in worker processes taking turns (:mod:`.graph_chunks`);
  skipped with ``ort``;
* ``graph_exporters``: the first of those frames' graph at the most points timed, written by the
  TorchScript exporter with its tile loop (16 a turn; the default until this release) and by
  ``torch.export`` (the default): time, file
  size, nodes and export time, the two graphs in worker processes taking turns, and their masks'
  IoU (:func:`.graph_chunks.exporters`); skipped with ``ort``;
* ``graph_parts``: the detector, encoder, decoder and high-resolution head of the first of those
  frames, each exported alone and run by ONNX Runtime against the same module eager, on the
  batches that frame gives (:mod:`.graph_parts`): how the two runtimes' kernels compare on this
  machine, without the rest of the graph; skipped with ``ort``;
* ``ort_session``: the stitched frame's 0-point graph, its first calls and peak memory with
  ONNX Runtime's memory pattern on (its default) and off (what :class:`~crackess.export.ort.OrtPipeline` runs), in
  fresh subprocesses in turns (:mod:`.ort_session`); skipped with ``ort``;
* ``allocator``: survey frames at 0 points with glibc's default ``malloc`` thresholds against
  :func:`crackess.runtime.tune_allocator` (what the ``crackess`` command runs), in fresh
  subprocesses started in turns (:mod:`.allocator`); this report's other rows run in the
  allocator of the process that runs the harness (``machine.allocator``);
* ``survey``: self-prompted survey frames (``nha12d_dev``, 1920 x 1080) with the shipped
  defaults at 0 and 4 points, in fp32 and (where the CPU has it) bf16, against the network of the
  best published model there, UNet-VGG16 (:mod:`.peers`, channels-last, same precision), timed in
  alternating rounds (the minimum of the rounds); with the issue's targets beside the ratios,
  and ``stage_s_per_frame``: each pipeline stage's seconds a frame (detect, segment, paste,
  measure; the minimum over the rounds), which says where bf16 gains and where it does not;
  and ``bf16_gain_by_op``: one profiled pass of the 0-point pipelines (after the timed rounds)
  split into convolutions, matrix products and every other op, each class's seconds a frame in
  fp32 and bf16 and its gain. The end-to-end gain is the fp32-share-weighted harmonic mean of
  the class gains, so it cannot pass the convolutions' gain unless the other ops gain more.

Each timing is the median of ``repeats`` calls after ``warmup`` calls. ``targets`` lists every
target of the frame-rate work beside what this run measured (``met`` true or false), and
``machine.cpu_steal_fraction`` how much CPU time the hypervisor took during the run.
"""

from __future__ import annotations

import gc
import os
import tempfile
import time
from typing import Any

import cv2
import numpy as np
import torch

from crackess.data.boxes import gt_box_prompts, jitter_boxes
from crackess.data.datasets import open_dataset
from crackess.errors import DataError
from crackess.export.ort import check_providers
from crackess.export.pipeline_graph import export_pipeline
from crackess.segment import EdgeSAM

from crackess._checks import check_device
from crackess.errors import InputError
from crackess.pipeline.precision import bf16_support

from .cmrm import run as cmrm_run
from . import allocator, graph_chunks, graph_parts, memory, ort_session
from .render import Table, text
from .common import (StealMeter, Timing, check_json_path, describe_machine, mask_iou, set_threads, synchronize,
                     time_alternating, time_call)
from .peers import unet_vgg16_runner
from .system import (active_tiles, bar_chart_png, build_models, finish, make_pipeline, stitched_frame,
                     survey_frames)
from .vit_b import SamViTB, sam_package_encoder

FULL: dict[str, Any] = {"images": 8, "repeats": 3, "warmup": 1, "graph_hw": (2000, 3500), "box_counts": (1, 4, 16),
        "sam_repeats": 2, "sam_size": 1024, "ort_points": (0, 4), "ort_repeats": 5, "ort_warmup": 2,
        "ort_real": True, "ort_session_calls": 5, "survey_frames": 3, "survey_rounds": 3, "survey_hw": None}
QUICK: dict[str, Any] = {"images": 2, "repeats": 1, "warmup": 1, "graph_hw": (192, 256), "box_counts": (1, 4),
                         "sam_repeats": 1, "sam_size": 256, "ort_points": (0,), "ort_repeats": 2, "ort_warmup": 1,
                         "ort_real": False, "ort_session_calls": 2, "survey_frames": 1, "survey_rounds": 1, "survey_hw": (135, 240)}
# What the frame-rate work aims at (speed over UNet-VGG16 on a 1920 x 1080 frame, 2 threads).
SURVEY_TARGETS: dict[str, Any] = {"fp32": {"0": 14.0, "4": 10.0}, "bf16": {"0": 20.0, "4": 14.0},
                                  "bf16_over_fp32": 1.8}
# graph / eager at 0 and 4 points (at least), mask IoU (at least), 16 jittered boxes / 1 (at most),
# peak RSS of a 2000 x 3500 frame in MB of 10**6 bytes (at most)
GRAPH_TARGETS = {"0": 1.2, "4": 1.0, "mask_iou": 0.99}
#: the torch.export graph against the TorchScript one (at most): ONNX Runtime time and file size
EXPORTER_TARGETS = {"time": 1.1, "file": 1.1}
JITTER_TARGET = 1.3
RSS_TARGET_MB = 1500.0
JITTER_BOXES = 16


def _cmrm_ratio(models, samples, repeats, warmup, dev) -> dict:
    """Throughput with 4-point CMRM over none, GT boxes; ``ratio`` with ``result.initial_mask`` filled
    (the default), ``ratio_final_only`` with ``initial_mask=False`` (what the CLI and the graph run)."""
    out = {}
    boxes = [gt_box_prompts(s.mask) for s in samples]
    for key, p, kw in (("none", 0, {}), ("cmrm4", 4, {}), ("cmrm4_final", 4, {"initial_mask": False})):
        pipe = make_pipeline(models, p, device=dev, **kw)

        def go(pipe=pipe):
            for s, b in zip(samples, boxes):
                pipe(s.image, boxes=b)

        out[key] = time_call(go, dev, repeats, warmup).to_dict()
    n = len(samples)
    return {"images": n, "no_cmrm": out["none"], "cmrm4": out["cmrm4"], "cmrm4_final_only": out["cmrm4_final"],
            "fps_no_cmrm": n / out["none"]["median_s"], "fps_cmrm4": n / out["cmrm4"]["median_s"],
            "fps_cmrm4_final_only": n / out["cmrm4_final"]["median_s"],
            "ratio": out["none"]["median_s"] / out["cmrm4"]["median_s"],
            "ratio_final_only": out["none"]["median_s"] / out["cmrm4_final"]["median_s"]}


def _ort_ratio(models, frame, repeats, warmup, dev, threads, keep_graph: str | None, points: int = 4,
               dynamic_tiles: bool = True, probe=None, providers: list[str] | None = None) -> dict:
    """ONNX Runtime on the exported single graph over the eager pipeline, same frame, detector boxes,
    the same outputs on both sides, in ``repeats`` rounds of one call each (the order flips every
    round); the graph runs in an :class:`~.ort_session.OrtWorker` process. The session's warm-up
    calls are timed too (``ort.first_calls_s``). ``probe(path)``, when given, runs on the graph
    file before it is deleted; its result is the row's ``probe``. The graph is exported from the
    CPU models (``providers``: the session's, default ONNX Runtime's CPU one); the eager side runs
    on ``dev``."""
    # the export traces on the CPU; the eager side is timed on the benchmark's device
    pipe = make_pipeline(models, points, initial_mask=False)
    eager_pipe = pipe if dev.type == "cpu" else make_pipeline(models, points, initial_mask=False, device=dev)
    h, w = frame.shape[:2]
    folder = tempfile.mkdtemp(prefix="crackess-bench-")
    path = keep_graph or os.path.join(folder, "pipeline.onnx")
    t0 = time.perf_counter()
    rep = export_pipeline(pipe, path, h, w, dynamic_tiles=dynamic_tiles)
    export_s = time.perf_counter() - t0
    gc.collect()

    def eager_call() -> float:
        synchronize(dev)
        t = time.perf_counter()
        eager_pipe(frame)
        synchronize(dev)
        return time.perf_counter() - t

    with ort_session.OrtWorker(path, frame, threads, providers=providers) as worker:
        first = [worker.call() for _ in range(warmup)]
        for _ in range(warmup):
            eager_pipe(frame)
        samples: dict[str, list[float]] = {"eager": [], "ort": []}
        for r in range(repeats):
            for side in (("eager", "ort") if r % 2 == 0 else ("ort", "eager")):
                samples[side].append(eager_call() if side == "eager" else worker.call())
        peak = worker.peak_mib()
        b_mask, b_boxes = worker.result()
    a = eager_pipe(frame)
    eager = Timing(samples["eager"], warmup).to_dict()
    ort = {**Timing(samples["ort"], warmup).to_dict(), "first_calls_s": first, "peak_mib": peak}
    iou = mask_iou(a.mask, b_mask)
    probed = probe(path) if probe is not None else None
    if not keep_graph:
        os.unlink(path)
        os.rmdir(folder)
    return {"frame_hw": [h, w], "points": points, "tiles": "dynamic" if rep.dynamic_tiles else "static",
            "tile_chunk": rep.tile_chunk,
            "export_s": export_s, "graph_mb": rep.bytes / 1e6, "graph_nodes": rep.nodes,
            "max_boxes": rep.max_boxes, "boxes_found_eager": len(a.boxes), "boxes_found_ort": len(b_boxes),
            "mask_iou_ort_vs_eager": iou, "eager": eager, "ort": ort, "ratio": eager["median_s"] / ort["median_s"],
            "ratio_of_minima": eager["min_s"] / ort["min_s"], "protocol": "alternating, graph in its own process",
            "eager_device": str(dev), "ort_providers": list(providers or ["CPUExecutionProvider"]),
            **({"probe": probed} if probe is not None else {})}


def _ort_frames(cfg, data_root, frame) -> list[tuple[str, np.ndarray]]:
    """The frames the graph is timed on: a real 1920 x 1080 validation frame (when the set is
    there) and the stitched inspection-sized frame."""
    out = []
    if cfg["ort_real"]:
        try:
            out.append(("nha12d_dev", survey_frames(1, data_root)[0]))
        except (DataError, FileNotFoundError, IndexError):
            pass
    out.append(("stitched", frame))
    return out


def _sam_ratio(repeats, warmup, dev, use_package: bool, size: int = 1024) -> dict:
    torch.manual_seed(0)
    ours = EdgeSAM(img_size=size, upsample_mode="bilinear").eval()
    vit = sam_package_encoder() if use_package and size == 1024 else None
    source = "segment-anything package" if vit is not None else "benchmarks.harness.vit_b"
    vit = (vit or SamViTB(img_size=size)).eval()
    ours, vit = ours.to(dev), vit.to(dev)
    x = torch.randn(1, 3, size, size, device=dev)
    boxes = torch.tensor([[100.0, 120.0, 600.0, 500.0], [300.0, 50.0, 900.0, 400.0]], device=dev) * (size / 1024)

    def seg_ours():
        ours.decode(ours.image_encoder(x), boxes=boxes)

    def seg_vit():
        ours.decode(vit(x), boxes=boxes)   # the same prompt encoder and decoder: SAM's and EdgeSAM's match

    with torch.inference_mode():
        t_ours = time_call(seg_ours, dev, repeats, warmup).to_dict()
        t_vit = time_call(seg_vit, dev, repeats, warmup).to_dict()
    return {"vit_b_source": source, "prompts": "2 boxes", "img_size": size, "edgesam": t_ours, "sam_vit_b": t_vit,
            "ratio": t_vit["median_s"] / t_ours["median_s"],
            "params_edgesam_encoder": sum(p.numel() for p in ours.image_encoder.parameters()),
            "params_vit_b_encoder": sum(p.numel() for p in vit.parameters())}


def _box_counts(models, frame, gt, counts, repeats, warmup, dev) -> dict:
    pipe = make_pipeline(models, 4, max_boxes=max(*counts, JITTER_BOXES), device=dev)
    boxes = gt_box_prompts(gt)
    rng = np.random.default_rng(0)
    h, w = frame.shape[:2]
    while len(boxes) < max(counts):   # too few cracks in the frame: add random boxes
        side = min(h, w) / 4
        x0, y0 = rng.uniform(0, w - side), rng.uniform(0, h - side)
        bw, bh = rng.uniform(side / 4, side, size=2)
        boxes = np.concatenate([np.reshape(boxes, (-1, 4)), [[x0, y0, x0 + bw, y0 + bh]]])
    out, tiles = {}, {}
    for k in counts:
        def call(k: int = k) -> object:
            return pipe(frame, boxes=boxes[:k])

        out[str(k)] = time_call(call, dev, repeats, warmup).to_dict()
        tiles[str(k)] = active_tiles(pipe, boxes[:k], (h, w))
    first, last = str(counts[0]), str(counts[-1])
    dt = out[last]["median_s"] - out[first]["median_s"]
    # one crack, many overlapping prompts (a detector's duplicates): the cost should follow the
    # area the boxes cover, which barely grows
    one = np.reshape(boxes, (-1, 4))[:1]
    jittered = np.concatenate([one, jitter_boxes(np.repeat(one, JITTER_BOXES - 1, 0), rng, image_size=(h, w))])
    jt = time_alternating({"1": lambda: pipe(frame, boxes=one), "jittered": lambda: pipe(frame, boxes=jittered)},
                          dev, repeats, warmup)
    one_t, jit_t = jt["1"].to_dict(), jt["jittered"].to_dict()
    jit = {"boxes": JITTER_BOXES, "one_box": one_t, "jittered": jit_t, "ratio": jit_t["median_s"] / one_t["median_s"],
           "active_tiles": {"1": active_tiles(pipe, one, (h, w)), "jittered": active_tiles(pipe, jittered, (h, w))}}
    # the eager pipeline encodes only the tiles that hold part of a box, so its cost follows the
    # boxes' area: the time per extra tile says more than the time per extra box
    return {"frame_hw": [h, w], "times": out, "active_tiles": tiles, "grid_tiles": active_tiles(pipe, None, (h, w)),
            "ratio": out[last]["median_s"] / out[first]["median_s"],
            "tile_ratio": tiles[last] / max(tiles[first], 1),
            "per_box_s": dt / max(counts[-1] - counts[0], 1),
            "per_tile_s": dt / max(tiles[last] - tiles[first], 1), "jittered": jit}


#: Op classes of :func:`_op_class_seconds`: a profiler key (``aten::...``) goes to the first class
#: one of whose names it contains; everything else is ``other``.
OP_CLASSES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("convolution", ("conv",)),
    ("matmul", ("addmm", "aten::mm", "bmm", "aten::matmul", "aten::linear", "scaled_dot_product")),
)


def op_class_of(key: str) -> str:
    """The :data:`OP_CLASSES` class of a profiler op name, or ``"other"``."""
    for name, parts in OP_CLASSES:
        if any(part in key for part in parts):
            return name
    return "other"


def _op_class_seconds(fn, calls: int) -> dict[str, float]:
    """Self CPU seconds per call of ``fn`` in each op class, from one profiled run of ``calls`` calls.

    Self times (an op's own time, without the ops it calls) add up to the profiled wall time
    of the ops, so the classes split the frame without counting anything twice. The profiler's
    own overhead lands mostly on the many small ops, so ``other`` reads somewhat high.
    """
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    out = {name: 0.0 for name, _ in OP_CLASSES} | {"other": 0.0}
    for ev in prof.key_averages():
        out[op_class_of(ev.key)] += ev.self_cpu_time_total * 1e-6 / calls
    return out


def _bf16_gain_by_op(runners: dict[str, Any]) -> dict:
    """``bf16_gain_by_op`` of the survey: the 0-point pipelines' op classes in fp32 and bf16."""
    (f32, n), (b16, _) = runners["crackess_fp32_0pt"], runners["crackess_bf16_0pt"]
    fp32_s, bf16_s = _op_class_seconds(f32, n), _op_class_seconds(b16, n)
    total = sum(fp32_s.values())
    return {"points": 0, "fp32_s": fp32_s, "bf16_s": bf16_s,
            "gain": {k: fp32_s[k] / bf16_s[k] if bf16_s[k] > 0 else float("nan") for k in fp32_s},
            "fp32_share": {k: v / total if total > 0 else float("nan") for k, v in fp32_s.items()},
            "profiled_gain": total / sum(bf16_s.values()) if sum(bf16_s.values()) > 0 else float("nan")}


def _survey_ratio(models, frames: list[np.ndarray], rounds: int, dev: torch.device | None = None) -> dict:
    """Seconds per frame, self-prompted, for crackess (0 and 4 points) and UNet-VGG16, per precision.

    Every runner is warmed up once, then all of them run once per round, in turn, so a slow
    spell of a shared machine hits each about equally; the minimum over rounds is kept.
    """
    dev = dev or torch.device("cpu")
    precisions = ["fp32"] + (["bf16"] if bf16_support(dev)[0] else [])
    runners: dict[str, Any] = {}
    calls: dict[str, list[dict[str, float]]] = {}      # per call: each stage's seconds a frame

    def crackess_runner(pipe, key: str):
        def run():
            res = [pipe(f) for f in frames]
            calls.setdefault(key, []).append({s: sum(r.timings.get(s, 0.0) for r in res) / len(res)
                                              for s in res[0].timings})
            return res
        return run

    for prec in precisions:
        for p in (0, 4):
            key = f"crackess_{prec}_{p}pt"
            runners[key] = (crackess_runner(make_pipeline(models, p, precision=prec, device=dev), key), len(frames))
        # one frame: the peer's cost depends only on the frame size, and it is by far the slowest runner
        runners[f"unet_vgg16_{prec}"] = (unet_vgg16_runner(frames[0].shape[:2], prec, dev), 1)
    times = time_alternating({k: fn for k, (fn, _) in runners.items()}, dev, rounds, warmup=1)
    best = {k: min(times[k].samples) / n for k, (_, n) in runners.items()}
    # each stage's minimum over the timed rounds (the first call is the warm-up): where the time
    # goes, and which stages bf16 speeds up
    stages = {k: {s: min(c[s] for c in v[1:]) for s in v[-1]} for k, v in calls.items() if len(v) > 1}
    out: dict[str, Any] = {"frame_hw": list(frames[0].shape[:2]), "frames": len(frames), "rounds": rounds,
                           "s_per_frame": best, "stage_s_per_frame": stages, "targets": SURVEY_TARGETS}
    for prec in precisions:
        for p in (0, 4):
            out[f"speed_over_unet_vgg16_{prec}_{p}pt"] = best[f"unet_vgg16_{prec}"] / best[f"crackess_{prec}_{p}pt"]
    if "bf16" in precisions:
        for p in (0, 4):
            out[f"bf16_over_fp32_{p}pt"] = best[f"crackess_fp32_{p}pt"] / best[f"crackess_bf16_{p}pt"]
        if dev.type == "cpu":   # the op split reads CPU self times; on a GPU they are launch costs
            out["bf16_gain_by_op"] = _bf16_gain_by_op(runners)
    return out


#: Rows that measure this process's CPU memory or allocator, or a CPU-only graph setting: on a GPU
#: run they would time the host, not the device, so ``device="cuda"`` leaves them out (``skipped``).
CPU_ONLY_ROWS: dict[str, str] = {
    "memory": "peak resident memory of the CPU process",
    "allocator": "glibc malloc thresholds of the CPU process",
    "ort_session": "ONNX Runtime's CPU memory pattern",
    "graph_chunks": "CPU peak memory of the graph's tile loop",
}
#: ``ort_provider`` names and the ONNX Runtime execution providers they ask for, fastest first
#: (ONNX Runtime runs a node its first provider cannot on the next one).
ORT_PROVIDERS: dict[str, list[str]] = {"cpu": ["CPUExecutionProvider"],
                                       "cuda": ["CUDAExecutionProvider", "CPUExecutionProvider"]}


def ort_providers(name: str | None, dev: torch.device) -> list[str]:
    """The ONNX Runtime providers for ``name`` (default: the benchmark device's type), refused
    with :class:`InputError` when this ONNX Runtime build lacks the first one."""
    name = dev.type if name is None else name
    if name not in ORT_PROVIDERS:
        raise InputError(f"ort_provider must be one of {sorted(ORT_PROVIDERS)}, got {name!r}")
    wanted = ORT_PROVIDERS[name]
    try:
        return check_providers(wanted)
    except InputError as exc:
        raise InputError(f"ort_provider {name!r} needs {wanted[0]}: {exc}; or pass ort_provider='cpu' "
                         "(--ort-provider cpu), or skip the graph rows (--skip ort)") from None


def device_skips(dev: torch.device, skip=()) -> dict[str, str]:
    """``{row: why}``: the :data:`CPU_ONLY_ROWS` a run on ``dev`` leaves out (none on the CPU), less
    those ``skip`` already names."""
    if dev.type == "cpu":
        return {}
    return {k: f"{why}: not a {dev.type} measurement" for k, why in CPU_ONLY_ROWS.items() if k not in skip}


def run(quick: bool = False, random_weights: bool = False, threads: int = 2, data: str = "uav_crack_kaggle:val",
        data_root=None, sam_package: bool = True, keep_graph: str | None = None, skip=(), device: str = "cpu",
        ort_provider: str | None = None) -> dict:
    """Every row of the report (module docstring) not in ``skip``.

    ``device``: where the eager pipelines, the peers and the segmenters run (``cpu``, ``cuda``,
    ``cuda:N``); on a GPU the CPU-process rows (:data:`CPU_ONLY_ROWS`) are left out and the
    frame-rate targets (set for two CPU threads) are not judged. ``ort_provider``: the graph's
    ONNX Runtime provider, ``cpu`` or ``cuda`` (default: the device's type). Both are checked
    before any work starts.
    """
    cfg = dict(QUICK if quick else FULL)
    dev = check_device(device)
    providers = ort_providers(ort_provider, dev) if "ort" not in skip else None
    skipped = device_skips(dev, skip)
    skip = tuple(skip) + tuple(skipped)
    set_threads(threads)
    t_start = time.perf_counter()
    steal = StealMeter()
    models = build_models(random_weights)
    ds = open_dataset(data, data_root=data_root)
    samples = [ds[i] for i in range(min(cfg["images"], len(ds)))]
    hw = cfg["graph_hw"]
    frame, gt = stitched_frame(data_root, hw) if hw[0] >= 1000 else (samples[0].image, samples[0].mask)
    if frame.shape[:2] != tuple(hw):
        frame = cv2.resize(frame, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
        gt = cv2.resize(gt.astype(np.uint8), (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST) > 0
    rep: dict = {"benchmark": "speed", "quick": bool(quick), "weights": models[4], "img_size": models[0].img_size,
                 "threads": threads, "repeats": cfg["repeats"], "warmup": cfg["warmup"],
                 "ort_repeats": cfg["ort_repeats"], "ort_warmup": cfg["ort_warmup"], "device": str(dev),
                 "ort_providers": providers, "skipped": skipped}
    if "cmrm" not in skip:
        rep["cmrm4_over_none"] = _cmrm_ratio(models, samples, cfg["repeats"], cfg["warmup"], dev)
    if "ort" not in skip:
        runs = []
        for name, f in _ort_frames(cfg, data_root, frame):
            for p in cfg["ort_points"]:
                # two warm-up calls each: ONNX Runtime's arena grows over its first calls on the graph's
                # data-dependent tile batch (measured: 3.9, 4.9, then 3.1-3.3 s at 2000 x 3500)
                probe = None
                if name == "stitched" and p == cfg["ort_points"][0] and "ort_session" not in skip:
                    def probe(path: str, f: np.ndarray = f) -> dict:
                        return ort_session.run(path, f, threads, calls=cfg["ort_session_calls"])
                r = _ort_ratio(models, f, cfg["ort_repeats"], cfg["ort_warmup"], dev, threads, keep_graph, p,
                               probe=probe, providers=providers)
                if "probe" in r:
                    rep["ort_session"] = {"points": p, **r.pop("probe")}
                runs.append({"frame": name, **r})
        rep["ort_over_eager_runs"] = runs
        # the headline row: the inspection-sized frame with the most points timed
        rep["ort_over_eager"] = [r for r in runs if r["frame"] == "stitched"][-1]
        if "graph_chunks" not in skip:
            p = cfg["ort_points"][-1]
            rows = [(name, graph_chunks.run(models, f, p, cfg["ort_repeats"], cfg["ort_warmup"], threads))
                    for name, f in _ort_frames(cfg, data_root, frame)]
            rep["graph_chunks"] = [{"frame": name, **r} for name, r in rows if r is not None]
        if "graph_exporters" not in skip:
            name, f = _ort_frames(cfg, data_root, frame)[0]
            rep["graph_exporters"] = {"frame": name, **graph_chunks.exporters(
                models, f, cfg["ort_points"][-1], cfg["ort_repeats"], cfg["ort_warmup"], threads)}
        if "graph_parts" not in skip:
            name, f = _ort_frames(cfg, data_root, frame)[0]
            rep["graph_parts"] = {"frame": name, **graph_parts.run(models, f, cfg["ort_repeats"], cfg["ort_warmup"],
                                                                   threads, dev, providers)}
    if "reference" not in skip:
        c = cmrm_run(quick=True, device=str(dev), threads=threads, data_root=data_root, progress=False)
        rep["tensor_cmrm_over_reference"] = {"ratio": c["tensor_speedup_vs_reference"], "batch": c["batch"],
                                             "agreement_rate": c["tensor_agreement_rate"]}
        rep["cmrm_engine_over_reference"] = {"engine": c["engine"], "ratio": c["speedup_vs_reference"],
                                             "batch": c["batch"], "agreement_rate": c["agreement_rate"]}
    if "sam" not in skip:
        rep["segmenter_over_sam_vit_b"] = _sam_ratio(cfg["sam_repeats"], 1, dev, sam_package, cfg["sam_size"])
    if "survey" not in skip:
        rep["survey"] = _survey_ratio(models, survey_frames(cfg["survey_frames"], data_root, cfg["survey_hw"]),
                                      cfg["survey_rounds"], dev)
    if "boxes" not in skip:
        rep["boxes"] = _box_counts(models, frame, gt, cfg["box_counts"], cfg["repeats"], cfg["warmup"], dev)
    if "memory" not in skip:
        m = memory.run(quick, random_weights, threads, points=(4,))
        rep["memory"] = m["variants"]["4"]
    if "allocator" not in skip:
        rep["allocator"] = allocator.run(quick, random_weights, threads, data_root)
        # inspection-sized frames: the sliced detector's batch makes blocks of 64-256 MiB there
        rep["allocator_stitched"] = allocator.run(quick, random_weights, threads, data_root, frames=2,
                                                  source="stitched")
    # the targets are set for two CPU threads: a GPU run reports its figures without judging them
    rep["targets"] = targets(rep) if dev.type == "cpu" else []
    rep["machine"] = describe_machine(dev)
    rep["machine"]["cpu_steal_fraction"] = steal.fraction()
    rep["wall_s"] = time.perf_counter() - t_start
    return rep


def targets(rep: dict) -> list[dict]:
    """Every frame-rate target this report measured: ``{"name", "measured", "target", "at_most", "met"}``."""
    out: list[dict] = []

    def add(name: str, measured: float, target: float, at_most: bool = False) -> None:
        met = measured <= target if at_most else measured >= target
        out.append({"name": name, "measured": float(measured), "target": float(target), "at_most": at_most,
                    "met": bool(met)})

    sv = rep.get("survey")
    if sv:
        hw = "x".join(str(v) for v in sv["frame_hw"])
        for prec in ("fp32", "bf16"):
            for p in ("0", "4"):
                key = f"speed_over_unet_vgg16_{prec}_{p}pt"
                if key in sv:
                    add(f"{hw} {prec}, {p} points: speed over UNet-VGG16", sv[key], sv["targets"][prec][p])
        for p in ("0", "4"):
            if f"bf16_over_fp32_{p}pt" in sv:
                add(f"{hw} bf16 / fp32, {p} points", sv[f"bf16_over_fp32_{p}pt"], sv["targets"]["bf16_over_fp32"])
    for o in rep.get("ort_over_eager_runs", []):
        hw = f"{o['frame_hw'][0]}x{o['frame_hw'][1]}"
        add(f"{hw} graph / eager, {o['points']} points", o["ratio"], GRAPH_TARGETS[str(o["points"])])
        add(f"{hw} graph mask IoU, {o['points']} points", o["mask_iou_ort_vs_eager"], GRAPH_TARGETS["mask_iou"])
    ge = rep.get("graph_exporters")
    if ge:
        hw = f"{ge['frame_hw'][0]}x{ge['frame_hw'][1]}"
        add(f"{hw} torch.export graph / TorchScript graph, time", ge["dynamo_over_torchscript_time"],
            EXPORTER_TARGETS["time"], at_most=True)
        add(f"{hw} torch.export graph / TorchScript graph, file", ge["dynamo_over_torchscript_file"],
            EXPORTER_TARGETS["file"], at_most=True)
        add(f"{hw} torch.export graph mask IoU against TorchScript's", ge["mask_iou"], GRAPH_TARGETS["mask_iou"])
    if "boxes" in rep and "jittered" in rep["boxes"]:
        j = rep["boxes"]["jittered"]
        add(f"{j['boxes']} jittered boxes / 1 box", j["ratio"], JITTER_TARGET, at_most=True)
    if "memory" in rep:
        m = rep["memory"]
        add(f"peak RSS (MB), {m['frame_hw'][0]}x{m['frame_hw'][1]}, {m['points']} points",
            m["peak_mib"] * 2 ** 20 / 1e6, RSS_TARGET_MB, at_most=True)
    return out


def _s(t: dict) -> str:
    return f"{t['median_s']:.3f} s"


def _ratio_rows(rep: dict) -> list[list[str]]:
    """``[what, value, detail]`` for every ratio the report holds, one family after another."""
    rows: list[list[str]] = []
    if "cmrm4_over_none" in rep:
        c = rep["cmrm4_over_none"]
        rows.append(["CMRM-4 over no-CMRM throughput", f"{c['ratio']:.3f}",
                     f"{c['fps_cmrm4']:.2f} vs {c['fps_no_cmrm']:.2f} images/s, {c['images']} images, GT boxes; "
                     "paper: 0.43"])
        if "ratio_final_only" in c:
            rows.append(["CMRM-4 over no-CMRM throughput, initial_mask=False (the CLI, the graph)",
                         f"{c['ratio_final_only']:.3f}", f"{c['fps_cmrm4_final_only']:.2f} images/s"])
    for o in rep.get("ort_over_eager_runs", []):
        on_dev = (f"; eager on {o['eager_device']}, graph on {o['ort_providers'][0]}"
                  if o.get("eager_device", "cpu") != "cpu" else "")
        minima = f"; ratio of the fastest calls {o['ratio_of_minima']:.3f}" if "ratio_of_minima" in o else ""
        rows.append([f"ONNX Runtime single graph over eager, {o['frame_hw'][0]}x{o['frame_hw'][1]}, "
                     f"{o.get('points', 4)} points", f"{o['ratio']:.3f}",
                     f"eager {_s(o['eager'])}, ORT {_s(o['ort'])}; {o['boxes_found_eager']} boxes, "
                     f"{o.get('tiles', 'static')} tiles; mask IoU {o['mask_iou_ort_vs_eager']:.4f}; export "
                     f"{o['export_s']:.0f} s, {o['graph_mb']:.1f} MB, {o.get('graph_nodes', '?')} nodes{minima}{on_dev}"])
    if "tensor_cmrm_over_reference" in rep:
        t = rep["tensor_cmrm_over_reference"]
        rows.append([f"tensor CMRM ({rep.get('device', 'cpu').split(':')[0]}) over reference CMRM",
                     f"{t['ratio']:.4f}", f"point extraction only, batch {t['batch']}, agreement "
                     f"{t['agreement_rate']:.3f} (`crackess bench cmrm`)"])
    if "cmrm_engine_over_reference" in rep:
        t = rep["cmrm_engine_over_reference"]
        rows.append([f"pipeline CMRM engine (auto = {t['engine']}) over reference CMRM", f"{t['ratio']:.3f}",
                     f"point extraction only, batch {t['batch']}, agreement {t['agreement_rate']:.3f}"])
    if "segmenter_over_sam_vit_b" in rep:
        s = rep["segmenter_over_sam_vit_b"]
        rows.append([f"EdgeSAM over SAM ViT-B (encoder + decoder, {s['img_size']} px)", f"{s['ratio']:.2f}",
                     f"ViT-B {_s(s['sam_vit_b'])}, EdgeSAM {_s(s['edgesam'])}, same 2 box prompts, random weights; "
                     f"ViT-B from {s['vit_b_source']}; paper: 4.3 on a GPU"])
    rows += _survey_rows(rep.get("survey"))
    if "boxes" in rep:
        b = rep["boxes"]
        tiles = b.get("active_tiles", {})
        parts = ", ".join(f"{k}: {v['median_s']:.2f} s ({tiles.get(k, '?')} tiles)" for k, v in b["times"].items())
        rows.append([f"pipeline time by box count, {b['frame_hw'][0]}x{b['frame_hw'][1]}, 4 points: per extra tile",
                     f"{b['per_tile_s']:.3f} s", f"{parts}; about {b['per_box_s']:.2f} s per extra box"])
        if "jittered" in b:
            j = b["jittered"]
            rows.append([f"{j['boxes']} boxes jittered around one crack over its box alone", f"{j['ratio']:.2f}",
                         f"{j['jittered']['median_s']:.2f} s vs {j['one_box']['median_s']:.2f} s, "
                         f"{j['active_tiles']['jittered']} vs {j['active_tiles']['1']} tiles encoded"])
    for al in (rep[k] for k in ("allocator", "allocator_stitched") if k in rep):
        for prec in ("fp32", "bf16"):
            if prec in al:
                r = al[prec]
                rows.append([f"{al.get('source', 'survey')} frame {al['frame_hw'][0]}x{al['frame_hw'][1]}, 0 points, "
                             f"{prec}: glibc's default malloc over tune_allocator()", f"{r['untuned_over_tuned']:.2f}",
                             f"{r['s_per_frame']['untuned']:.3f} vs {r['s_per_frame']['tuned']:.3f} s a frame, "
                             f"{r['faults_per_frame']['untuned']:.0f} vs {r['faults_per_frame']['tuned']:.0f} page "
                             f"faults a frame; fresh processes in turns, {al['pairs']} pairs"])
    for g in rep.get("graph_chunks", []):
        o, c = g["one_batch"], g["chunked"]
        rows.append([f"graph {g['frame_hw'][0]}x{g['frame_hw'][1]}, {g['points']} points: tiles {g['tile_chunk']} a "
                     "turn (Loop) over one batch, time / peak memory",
                     f"{g['chunked_over_one_batch_time']:.2f} / {g['chunked_over_one_batch_peak']:.2f}",
                     f"{c['median_s']:.2f} vs {o['median_s']:.2f} s, {c['peak_mib']:.0f} vs {o['peak_mib']:.0f} MiB, "
                     f"{c['graph_mb']:.0f} vs {o['graph_mb']:.0f} MB file; masks "
                     f"{'identical' if g['masks_equal'] else 'DIFFERENT'}; workers in turns"])
    ge = rep.get("graph_exporters")
    if ge:
        t, d = ge["torchscript"], ge["dynamo"]
        rows.append([f"graph {ge['frame_hw'][0]}x{ge['frame_hw'][1]}, {ge['points']} points: torch.export's over the "
                     "TorchScript exporter's, time / file", f"{ge['dynamo_over_torchscript_time']:.2f} / "
                     f"{ge['dynamo_over_torchscript_file']:.2f}",
                     f"{d['median_s']:.2f} vs {t['median_s']:.2f} s, {d['graph_mb']:.1f} vs {t['graph_mb']:.1f} MB, "
                     f"{d['graph_nodes']} vs {t['graph_nodes']} nodes, export {d['export_s']:.0f} vs {t['export_s']:.0f} s, "
                     f"tiles one batch vs {t['tile_chunk']} a turn; mask IoU {ge['mask_iou']:.4f}; workers in turns"])
    if "graph_parts" in rep:
        gp = rep["graph_parts"]
        parts = ", ".join(f"{k} {v['eager_over_ort']:.2f}x ({v['eager']['median_s']:.3f} vs {v['ort']['median_s']:.3f} s, "
                          f"outputs within {v['max_abs_diff']:.1e})" for k, v in gp["parts"].items())
        rows.append([f"the graph's parts alone, {gp['tiles']} tiles, {gp['slices']} detector slices: eager over "
                     "ONNX Runtime", f"{gp['eager_over_ort']:.2f}",
                     f"{parts}; random inputs; ONNX Runtime in a worker, turns"])
    o = rep.get("ort_session")
    if o and "second_call_on_over_off" in o:
        calls = " / ".join(f"{t:.2f}" for t in o["on"]["calls_s"]), " / ".join(f"{t:.2f}" for t in o["off"]["calls_s"])
        rows.append([f"graph {o['frame_hw'][0]}x{o['frame_hw'][1]}, {o['points']} points, second call: ONNX Runtime's "
                     "memory pattern on over off (OrtPipeline's)", f"{o['second_call_on_over_off']:.2f}",
                     f"first {o['calls']} calls {calls[0]} s against {calls[1]} s; peak {o['on']['peak_mib']:.0f} vs "
                     f"{o['off']['peak_mib']:.0f} MiB; fresh processes"])
    if "memory" in rep:
        m = rep["memory"]
        rows.append([f"peak RSS, {m['frame_hw'][0]}x{m['frame_hw'][1]}, {m['points']} points", f"{m['peak_mib']:.0f} MiB",
                     f"fresh process; {m['after_load_mib']:.0f} MiB with the models loaded"])
    return rows


def _survey_rows(sv: dict | None) -> list[list[str]]:
    if not sv:
        return []
    rows: list[list[str]] = []
    spf, hw = sv["s_per_frame"], f"{sv['frame_hw'][0]}x{sv['frame_hw'][1]}"
    for prec in ("fp32", "bf16"):
        if f"unet_vgg16_{prec}" in spf:
            r0, r4 = (sv[f"speed_over_unet_vgg16_{prec}_{p}pt"] for p in (0, 4))
            rows.append([f"survey frame {hw}, self-prompted, {prec}: crackess over UNet-VGG16 at 0 / 4 points",
                         f"{r0:.1f} / {r4:.1f}", f"UNet-VGG16 {spf[f'unet_vgg16_{prec}']:.2f} s, crackess "
                         f"{spf[f'crackess_{prec}_0pt']:.3f} / {spf[f'crackess_{prec}_4pt']:.3f} s a frame; the minimum "
                         f"of {sv['rounds']} alternating rounds over {sv['frames']} frames"])
    if "bf16_over_fp32_0pt" in sv:
        rows.append([f"survey frame {hw}: bf16 over fp32 end to end at 0 / 4 points",
                     f"{sv['bf16_over_fp32_0pt']:.2f} / {sv['bf16_over_fp32_4pt']:.2f}", "the same rounds"])
    g = sv.get("bf16_gain_by_op")
    if g:
        names = {"convolution": "convolutions", "matmul": "matrix products", "other": "other ops"}
        cells = ", ".join(f"{names.get(k, k)} {g['gain'][k]:.2f}x ({100 * g['fp32_share'][k]:.0f} % of fp32)"
                          for k in g["gain"])
        rows.append([f"survey frame {hw}, {g['points']} points: bf16 gain by op class", f"{g['profiled_gain']:.2f}",
                     f"{cells}; one profiled pass (torch.profiler self times): the end-to-end gain is their "
                     "fp32-share-weighted harmonic mean"])
    st = sv.get("stage_s_per_frame", {})
    for npts in (0, 4):
        by_prec = [(prec, st[f"crackess_{prec}_{npts}pt"]) for prec in ("fp32", "bf16") if st.get(f"crackess_{prec}_{npts}pt")]
        if by_prec:
            cells = ", ".join(f"{n} " + " / ".join(f"{r[n]:.3f}" for _, r in by_prec) for n in by_prec[0][1])
            total = " / ".join(f"{sum(r.values()):.3f} s" for _, r in by_prec)
            rows.append([f"survey frame {hw}, {npts} points: seconds a frame by stage, "
                         f"{' / '.join(p for p, _ in by_prec)}", total,
                         f"{cells}; each stage's minimum over the same rounds"])
    return rows


def tables(rep: dict) -> list[Table]:
    """The report's ratios and its targets, for the text table and ``RESULTS.md`` alike."""
    dev = rep.get("device", "cpu")
    title = (f"speed ({rep['weights']} weights, segmenter {rep['img_size']} px, {rep['threads']} threads, "
             f"median of {rep['repeats']} after {rep.get('warmup', '?')} warm-up" + (f", eager on {dev}" if dev != "cpu" else "")
             + (f", graph on {rep['ort_providers'][0]}" if rep.get("ort_providers") and dev != "cpu" else "") + ")")
    notes = [f"left out: {row} ({why})" for row, why in (rep.get("skipped") or {}).items()]
    steal = rep.get("machine", {}).get("cpu_steal_fraction")
    if steal is not None:
        notes.append(f"CPU time taken by the hypervisor during the run: {100 * steal:.0f} %")
    out = [Table(title, ["ratio", "value", "detail"], _ratio_rows(rep), bold=1, notes=notes)]
    if rep.get("targets"):
        out.append(Table("frame-rate targets, from the same run", ["target", "measured", "met"],
                         [[f"{t['name']} {'<=' if t['at_most'] else '>='} {t['target']:g}", f"{t['measured']:.3f}",
                           "yes" if t["met"] else "NO"] for t in rep["targets"]]))
    return out


def table(rep: dict) -> str:
    return text(tables(rep))


def plot(rep: dict, path: str) -> str:
    ratios = {}
    for key, label in (("cmrm4_over_none", "CMRM4/none"), ("ort_over_eager", "ORT/eager"),
                       ("segmenter_over_sam_vit_b", "EdgeSAM/ViT-B")):
        if key in rep:
            ratios[label] = {"ratio": rep[key]["ratio"]}
    return bar_chart_png(path, "speed ratios (higher = first is faster)", ratios, "ratio")


def run_from_args(args) -> int:
    check_json_path(args.json)
    rep = run(args.quick, args.random_weights, args.threads, args.data, args.data_root, not args.no_sam_package,
              args.keep_graph, tuple(args.skip or ()), device=args.device, ort_provider=args.ort_provider)
    return finish(args, rep, table, plot)



__all__ = ["run", "table", "tables", "plot", "run_from_args", "ort_providers", "device_skips", "CPU_ONLY_ROWS"]
