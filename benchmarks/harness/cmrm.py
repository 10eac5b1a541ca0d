"""``crackess bench cmrm``: the tensor CMRM against the paper's reference, on real crack crops.

What is measured
----------------
* **Inputs.** ``batch`` real ground-truth masks from the shared sets
  (:func:`~benchmarks.harness.common.load_crack_masks`), resized to ``size``,
  dilated by a 5x5 square as ``M``; ``M'`` is a seeded perturbation of ``M``
  (:func:`perturb`); kernel indices are drawn with the same seed from
  sizes 3..9 (indices 0..3): at 256 px, sizes of 15 and more erase most
  of these thin cracks, and a crop with nothing left costs the reference
  almost nothing, which would flatter it.
* **Agreement.** For the 2-, 4- and 6-point variants, the fraction of crops
  whose sorted ``(x, y, label)`` point set (labels >= 0) from
  :func:`~crackess.refine.engines.extract_prompts` in deterministic mode equals
  :func:`~crackess.refine.reference.reference_cmrm_points`; also whether the
  eroded maps are identical.
* **Engines.** The pipeline extracts points with the engine that
  ``cmrm_engine="auto"`` picks on the benchmark's device
  (:mod:`crackess.refine.engines`: OpenCV on a CPU, the tensor code on CUDA).
  ``engine`` names it; ``agreement_rate`` is that engine's agreement with the
  reference, ``tensor_agreement_rate`` the tensor code's.
* **Time.** Per variant, side by side in one process: the tensor version on
  the whole batch (one call), the auto engine on the whole batch (one call,
  tensors in and out, as the pipeline calls it) and the reference as a
  Python loop over the crops (OpenCV, on arrays prepared outside the clock),
  each warmed up and repeated; medians and IQR.
  ``speedup_vs_reference`` = reference median / auto-engine median and
  ``tensor_speedup_vs_reference`` = reference median / tensor median, for 4
  points (> 1 means faster than the reference).
* **Steps.** The tensor version's steps timed alone on the same batch:
  erosion, connected components, component table (which labels the maps
  itself, so ``component_table_only`` is the difference of the two
  medians), slice centres, and point selection.
* **Connected-component rounds.** Per eroded map (diff and inter of each
  crop), the smallest round count after which the labels equal the
  converged labels; eager mode runs one more round to see that nothing
  changed, and a batch runs until its slowest map has converged.
"""

from __future__ import annotations

import os
import time
from typing import Any

import cv2
import numpy as np
import torch

from crackess.refine.candidates import slice_candidates
from crackess.refine.components import component_table, connected_components
from crackess.refine.engines import extract_prompts, extract_prompts_opencv, resolve_engine
from crackess.refine.erosion import KERNEL_SIZES, erode_ellipse
from crackess.refine.prompts import POINTS_PER_SET
from crackess.refine.reference import reference_cmrm_points
from crackess.refine.selection import select_candidates

from .common import (
    check_json_path,
    check_positive,
    describe_machine,
    fmt_ms,
    load_crack_masks,
    parse_device,
    set_threads,
    time_call,
    write_json,
)
from .options import CMRM_FULL, CMRM_QUICK
from .render import Table, text

VARIANTS = (2, 4, 6)
KERNEL_INDEX_HIGH = 4  # exclusive: sizes 3..9

FULL, QUICK = CMRM_FULL, CMRM_QUICK


def perturb(m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A plausible re-segmentation ``M'`` of ``M``: grown or shrunk, shifted, with discs added or cut.

    Same recipe as the CMRM test fixtures, with the shift and disc radii
    scaled to the crop side so that a 256 px crop is disturbed like a
    128 px one.
    """
    s = m.shape[0]
    scale = max(1, s // 128)
    out = m.astype(np.uint8).copy()
    k = int(rng.integers(1, 4)) * 2 + 1
    if rng.random() < 0.5:
        out = cv2.dilate(out, np.ones((k, k), np.uint8))
    else:
        out = cv2.erode(out, np.ones((3, 3), np.uint8))
    dy, dx = (int(v) * scale for v in rng.integers(-4, 5, 2))
    out = np.roll(out, (dy, dx), (0, 1))
    for _ in range(int(rng.integers(0, 4))):
        cx, cy = (int(v) for v in rng.integers(0, s, 2))
        cv2.circle(out, (cx, cy), int(rng.integers(4 * scale, max(4 * scale + 1, s // 8))), int(rng.integers(0, 2)), -1)
    return out > 0


def make_batch(batch: int, size: int, seed: int = 0, data_root=None) -> dict:
    """Real ``(M, M', kernel index)`` triples for ``batch`` crops, all from ``seed``."""
    crops = load_crack_masks(batch, size, seed, data_root)
    rng = np.random.default_rng((seed, 1))
    dil = np.ones((5, 5), np.uint8)
    m = [cv2.dilate(c.mask.astype(np.uint8), dil) > 0 for c in crops]
    m2 = [perturb(a, rng) for a in m]
    kidx = [int(rng.integers(0, KERNEL_INDEX_HIGH)) for _ in crops]
    return {"m": m, "m2": m2, "kernel_index": kidx, "sources": [f"{c.source}/{c.stem}" for c in crops]}


def _point_set(points, labels) -> list[tuple[int, int, int]]:
    return sorted((int(x), int(y), int(lab)) for (x, y), lab in zip(points, labels) if lab >= 0)


def cc_rounds(eroded: torch.Tensor) -> list[int]:
    """Rounds each ``(H, W)`` map of ``eroded (N, H, W)`` needs before its labels stop changing.

    Round ``k`` of ``connected_components(..., iterations=k)`` is the state
    after ``k`` rounds of the eager loop, so the first ``k`` whose labels
    equal the converged ones is the count. Only maps that have not yet
    converged are relabelled at the next ``k``.
    """
    final = connected_components(eroded)
    n = eroded.shape[0]
    need = [0] * n
    todo = [i for i in range(n) if bool(eroded[i].any())]  # an empty map needs no round
    k = 0
    limit = eroded.shape[-1] * eroded.shape[-2]  # cannot be reached: each round links at least one pixel
    while todo and k < limit:
        k += 1
        sub = torch.tensor(todo)
        lab = connected_components(eroded[sub], iterations=k)
        same = (lab == final[sub]).flatten(1).all(1).tolist()
        for i, ok in zip(todo, same):
            if ok:
                need[i] = k
        todo = [i for i, ok in zip(todo, same) if not ok]
    return need


def run(batch: int | None = None, size: int = 256, device: str = "cpu", quick: bool = False, seed: int = 0,
        threads: int = 1, repeats: int | None = None, warmup: int | None = None, data_root=None,
        progress: bool = True) -> dict:
    """Run the benchmark and return the report (see the module docstring for what is in it)."""
    cfg = dict(QUICK if quick else FULL)
    if batch is not None:
        cfg["batch"] = check_positive("--batch", batch, 1, 1024)
    if repeats is not None:
        cfg["repeats"] = check_positive("--repeats", repeats, 1, 1000)
        cfg["step_repeats"] = min(cfg["step_repeats"], cfg["repeats"])
    if warmup is not None:
        cfg["warmup"] = check_positive("--warmup", warmup, 0, 100)
    size = check_positive("--size", size, 32, 2048)
    threads = check_positive("--threads", threads, 1, 1024)
    dev = parse_device(device)
    set_threads(threads)
    torch.manual_seed(seed)
    say = print if progress else (lambda *a, **k: None)
    # Metadata first: the code version and the machine's load as they were when measuring began.
    machine = describe_machine(dev)
    t_start = time.perf_counter()

    data = make_batch(cfg["batch"], size, seed, data_root)
    bsz = cfg["batch"]
    m_np, m2_np, kidx = data["m"], data["m2"], data["kernel_index"]
    m = torch.from_numpy(np.stack(m_np))[:, None].to(dev)
    m2 = torch.from_numpy(np.stack(m2_np))[:, None].to(dev)
    k = torch.tensor(kidx, dtype=torch.long, device=dev)
    # The reference gets uint8 0/1 arrays up front, so neither side pays a conversion inside the clock.
    m_u8 = [a.astype(np.uint8) for a in m_np]
    m2_u8 = [b.astype(np.uint8) for b in m2_np]

    engine = resolve_engine("auto", dev)
    engines = {"tensor": lambda p: extract_prompts(m, m2, k, p, deterministic=True),
               "opencv": lambda p: extract_prompts_opencv(m, m2, k, p, deterministic=True)}
    variants = {}
    agree_total = {"tensor": 0, "auto": 0}
    disagreements = []
    for pts in VARIANTS:
        per = POINTS_PER_SET[pts]
        refs = [reference_cmrm_points(a, b, KERNEL_SIZES[ki], per) for a, b, ki in zip(m_u8, m2_u8, kidx)]
        ref_sets = [_point_set(ref.points, ref.labels) for ref in refs]
        row: dict[str, Any] = {"points": pts, "crops_with_points": sum(1 for r in ref_sets if r),
               "mean_points_per_crop": float(np.mean([len(r) for r in ref_sets]))}
        for name, fn in (("tensor", engines["tensor"]), ("auto", engines[engine])):
            out = fn(pts)
            pts_cpu, lab_cpu = out.points.cpu().numpy(), out.labels.cpu().numpy()
            diff_cpu, inter_cpu = out.diff.cpu().numpy(), out.inter.cpu().numpy()
            same_pts = same_maps = 0
            for i, (ref, b) in enumerate(zip(refs, ref_sets)):
                a = _point_set(pts_cpu[i], lab_cpu[i])
                if a == b:
                    same_pts += 1
                else:
                    disagreements.append({"variant": pts, "engine": engine if name == "auto" else "tensor",
                                          "crop": i, "source": data["sources"][i],
                                          "kernel_size": KERNEL_SIZES[kidx[i]], "engine_points": a, "reference": b})
                same_maps += bool(np.array_equal(diff_cpu[i], ref.diff_eroded > 0)
                                  and np.array_equal(inter_cpu[i], ref.inter_eroded > 0))
            agree_total[name] += same_pts
            prefix = "" if name == "auto" else "tensor_"
            row[f"{prefix}agreement_rate"] = same_pts / bsz
            row[f"{prefix}eroded_maps_identical_rate"] = same_maps / bsz

        say(f"[cmrm] {pts} points: timing tensor, {engine} and the reference ({cfg['repeats']} repeats) ...",
            flush=True)
        t_tensor = time_call(lambda: engines["tensor"](pts), dev, cfg["repeats"], cfg["warmup"])
        t_auto = t_tensor if engine == "tensor" else time_call(lambda: engines[engine](pts), dev, cfg["repeats"],
                                                                 cfg["warmup"])

        def ref_loop():
            for a, b, ki in zip(m_u8, m2_u8, kidx):
                reference_cmrm_points(a, b, KERNEL_SIZES[ki], per)

        t_ref = time_call(ref_loop, torch.device("cpu"), cfg["repeats"], cfg["warmup"])
        row.update({
            "engine": engine,
            "tensor": t_tensor.to_dict(),
            "auto_engine": t_auto.to_dict(),
            "reference": t_ref.to_dict(),
            "speedup_vs_reference": t_ref.median / t_auto.median,
            "tensor_speedup_vs_reference": t_ref.median / t_tensor.median,
        })
        variants[str(pts)] = row

    # Steps of the tensor version, 4-point variant, same inputs as extract_prompts receives.
    say(f"[cmrm] per-step timings ({cfg['step_repeats']} repeats) ...", flush=True)
    m1, b2 = m, m2
    maps = torch.cat([m1 & ~b2, m1 & b2], dim=0)
    size_t = torch.tensor(KERNEL_SIZES, device=dev)[k]
    sizes2 = torch.cat([size_t, size_t])
    eroded = erode_ellipse(maps, sizes2)[:, 0]
    comps = component_table(eroded)
    cands = slice_candidates(eroded.float(), comps)
    r, w = cfg["step_repeats"], cfg["warmup"]
    steps = {
        "erosion": time_call(lambda: erode_ellipse(maps, sizes2), dev, r, w).to_dict(),
        "connected_components": time_call(lambda: connected_components(eroded), dev, r, w).to_dict(),
        "component_table_incl_cc": time_call(lambda: component_table(eroded), dev, r, w).to_dict(),
        "slices": time_call(lambda: slice_candidates(eroded.float(), comps), dev, r, w).to_dict(),
        "selection": time_call(lambda: select_candidates(cands, 2, size, None, True), dev, r, w).to_dict(),
    }
    steps["component_table_only_median_s"] = (steps["component_table_incl_cc"]["median_s"]
                                              - steps["connected_components"]["median_s"])

    say("[cmrm] counting connected-component rounds ...", flush=True)
    rounds = cc_rounds(eroded)
    nonempty = [v for v in rounds if v > 0]
    rounds_rep = {
        "per_map": rounds,
        "maps": len(rounds),
        "nonempty_maps": len(nonempty),
        "max": int(max(rounds)) if rounds else 0,
        "median_nonempty": float(np.median(nonempty)) if nonempty else 0.0,
        "eager_rounds_for_batch": (int(max(rounds)) + 1) if rounds else 1,
    }

    n_checked = len(VARIANTS) * bsz
    report = {
        "benchmark": "cmrm",
        "engine": engine,
        "agreement_rate": agree_total["auto"] / n_checked,
        "tensor_agreement_rate": agree_total["tensor"] / n_checked,
        "agreement_checked_crops": n_checked,
        "speedup_vs_reference": variants["4"]["speedup_vs_reference"],
        "tensor_speedup_vs_reference": variants["4"]["tensor_speedup_vs_reference"],
        "batch": bsz,
        "size": size,
        "quick": bool(quick),
        "seed": seed,
        "threads": threads,
        "repeats": cfg["repeats"],
        "warmup": cfg["warmup"],
        "step_repeats": cfg["step_repeats"],
        "kernel_sizes": [KERNEL_SIZES[i] for i in kidx],
        "kernel_sizes_drawn_from": list(KERNEL_SIZES[:KERNEL_INDEX_HIGH]),
        "sources": data["sources"],
        "unique_masks": len(set(data["sources"])),
        "variants": variants,
        "steps_4_points": steps,
        "cc_rounds": rounds_rep,
        "disagreements": disagreements,
        "machine": machine,
        "wall_s": None,
    }
    report["wall_s"] = time.perf_counter() - t_start
    report["machine"]["load_average_at_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return report


def tables(report: dict) -> list[Table]:
    """The report as the tables the command prints (and ``RESULTS.md`` shows)."""
    meta = report["machine"]
    rows = [[f"{key} points", fmt_ms(v.get("auto_engine", v["tensor"])), fmt_ms(v["tensor"]), fmt_ms(v["reference"]),
             f"{v['speedup_vs_reference']:.3f}", f"{v.get('tensor_speedup_vs_reference', v['speedup_vs_reference']):.4f}",
             f"{v['agreement_rate']:.3f}", f"{v.get('tensor_agreement_rate', v['agreement_rate']):.3f}"]
            for key, v in report["variants"].items()]
    title = (f"CMRM point extraction, batch {report['batch']} x {report['size']}^2 real crops, device "
             f"{meta['device']}, {report['threads']} thread(s), {report['repeats']} repeats after {report['warmup']} "
             f"warm-up ({'quick' if report['quick'] else 'full'}); cmrm_engine='auto' runs {report['engine']}")
    out = [Table(title, ["variant", f"auto = {report['engine']} ms (med ± IQR/2)", "tensor ms", "reference ms",
                         "auto speedup", "tensor speedup", "auto agreement", "tensor agreement"], rows, bold=4)]
    st = report.get("steps_4_points")
    if st:
        srows = [[name, fmt_ms(st[name])] for name in ("erosion", "connected_components", "component_table_incl_cc",
                                                       "slices", "selection")]
        srows.append(["component_table_only (diff of medians)", f"{st['component_table_only_median_s'] * 1e3:9.2f}"])
        cc = report["cc_rounds"]
        out.append(Table("tensor steps, 4 points", ["step", "ms (med ± IQR/2)"], srows, notes=[
            f"connected-component rounds per map: max {cc['max']}, median {cc['median_nonempty']} over "
            f"{cc['nonempty_maps']} non-empty maps (eager loop: {cc['eager_rounds_for_batch']} rounds for the batch)",
            f"agreement_rate {report['agreement_rate']:.4f} (tensor {report['tensor_agreement_rate']:.4f}) over "
            f"{report['agreement_checked_crops']} crop-variants; speedup_vs_reference (4 points) "
            f"{report['speedup_vs_reference']:.3f} (> 1: faster than the reference)"]))
    return out


def table(report: dict) -> str:
    return text(tables(report))


def run_from_args(args) -> int:
    check_json_path(args.json)
    report = run(batch=args.batch, size=args.size, device=args.device, quick=args.quick, seed=args.seed,
                 threads=args.threads, repeats=args.repeats, warmup=args.warmup, data_root=args.data_root)
    print(table(report))
    if args.json:
        write_json(args.json, report)
        print(f"wrote {args.json}")
    return 0

