"""``crackess bench variants``: fine-tuned only (0 points) against 2/4/6-point CMRM (paper Tables 2 and 3).

For each prompt source (ground-truth boxes, the paper's protocol, and the
detector's boxes) and each variant, the whole pipeline runs on every image of
a dataset split; the report holds precision, recall, IoU and Dice (per-image
means and pooled over all pixels, ``docs/metrics.md``) and FPS per variant.
"""

from __future__ import annotations

import time
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from crackess._checks import check_mask_threshold
from crackess.data.boxes import gt_box_prompts
from crackess.data.datasets import open_dataset
from crackess.metrics.detection import BoxStats
from crackess.metrics.segmentation import SegMetrics
from crackess.metrics.thin import ThinCrackMetrics
from crackess.pipeline.config import PipelineConfig
from crackess.pipeline.precision import check_precision

from .render import Table, text
from .common import check_json_path, describe_machine, set_threads
from .system import bar_chart_png, build_models, finish, make_pipeline

FULL: dict[str, Any] = {"max_images": None, "points": (0, 2, 4, 6)}
QUICK: dict[str, Any] = {"max_images": 3, "points": (0, 4)}


def run(data: str = "uav_crack_kaggle:val", points=None, prompts=("gt", "detector"), max_images: int | None = None,
        quick: bool = False, random_weights: bool = False, threads: int = 2, data_root=None,
        progress: bool = True, fallback: str | None = None, layouts=("native",), thresholds=None,
        weights_dir=None, precisions=("fp32",), confs=None, fuses=None, clearances=None, det_tiles=None,
        det_overlaps=None, mask_scores=None) -> dict:
    """``thresholds``: mask thresholds (logits) to run side by side (default: the weights' own);
    ``weights_dir``: a packed weights folder instead of the shipped one; ``precisions``: segmenter
    precisions (``"fp32"``, ``"bf16"``) to run side by side; ``det_tiles``: sliced-detector tile sizes
    (original pixels; default the weights' own) to run side by side, for box recall against slice size;
    ``det_overlaps``: their overlaps (shares of a tile; default :class:`PipelineConfig`'s);
    ``mask_scores``: ``min_mask_score`` cuts to run side by side (default the weights' own; 0 keeps
    every box)."""
    cfg = dict(QUICK if quick else FULL)
    points = tuple(points or cfg["points"])
    max_images = max_images if max_images is not None else cfg["max_images"]
    set_threads(threads)
    for t in thresholds or ():
        check_mask_threshold(t, "each of the mask thresholds")
    precisions = tuple(dict.fromkeys(precisions or ("fp32",)))
    for pr in precisions:
        check_precision(pr, "cpu")      # before loading models: bf16 is refused without native bf16
    models = build_models(random_weights, weights_dir=weights_dir)
    thresholds = tuple(thresholds) if thresholds else (models[8],)
    ds = open_dataset(data, data_root=data_root)
    n = len(ds) if max_images is None else min(max_images, len(ds))
    samples = [ds[i] for i in range(n)]
    results: dict[str, dict] = {}
    t_start = time.perf_counter()
    confs = tuple(confs) if confs else (models[5],)
    fuses = tuple(fuses) if fuses else (PipelineConfig().fuse_boxes,)
    clearances = tuple(clearances) if clearances else (PipelineConfig().neg_clearance,)
    tiles = tuple(det_tiles) if det_tiles else (models[7],)
    overlaps = tuple(det_overlaps) if det_overlaps else (PipelineConfig().det_overlap,)
    cuts = tuple(mask_scores) if mask_scores else (models.min_mask_score,)
    for c in cuts:
        PipelineConfig(min_mask_score=c)    # a bad value is refused before the first run
    for ov in overlaps:
        PipelineConfig(det_overlap=ov)      # a bad value is refused before the first run
    runs = [(pr, lay, src, p, thr, cf, fu, nc, dt, ov, ms) for pr in precisions for lay in layouts for thr in thresholds
            for cf in confs for fu in fuses for nc in clearances for dt in tiles for ov in overlaps for ms in cuts
            for src in prompts for p in points]
    for pr, lay, src, p, thr, cf, fu, nc, dt, ov, ms in runs:
        kw: dict[str, Any] = {"max_downscale": None, "det_tile": 0} if lay == "paper" else {"det_tile": dt}
        kw["det_overlap"] = ov
        kw.update(conf=cf, fuse_boxes=fu, neg_clearance=nc, min_mask_score=ms)
        pipe = make_pipeline(models, p, fallback=fallback, mask_threshold=thr, precision=pr, **kw)
        met = SegMetrics()
        cracked = SegMetrics()           # frames holding a crack only
        thin = ThinCrackMetrics()
        box_stats = BoxStats()
        free_with_cracks = 0
        point_dist: dict[int, list[float]] = {0: [], 1: []}     # label -> distance to the true crack
        stages: dict[str, float] = {}
        elapsed = 0.0
        boxes_used = 0
        dropped = 0
        for s in tqdm(samples, desc=f"{lay} {src} {p} pts", disable=not progress, dynamic_ncols=True):
            boxes = gt_box_prompts(s.mask) if src == "gt" else None
            t0 = time.perf_counter()
            r = pipe(s.image, boxes=boxes)
            elapsed += time.perf_counter() - t0
            boxes_used += len(r.boxes)
            dropped += len(r.dropped_boxes)
            met.update(r.mask, s.mask)
            thin.update(r.mask, s.mask)
            box_stats.update(r.boxes, s.mask)
            if p and s.mask.any():
                _point_distances(r.points, r.point_labels, s.mask, point_dist)
            if s.mask.any():
                cracked.update(r.mask, s.mask)
            else:
                free_with_cracks += int(len(r.cracks) > 0)
            for k, v in r.timings.items():
                stages[k] = stages.get(k, 0.0) + v
        scores = met.compute()
        key = f"{src}/{p}" if len(layouts) == 1 else f"{lay}/{src}/{p}"
        if len(thresholds) > 1:
            key = f"t{thr:g}/{key}"
        if len(precisions) > 1:
            key = f"{pr}/{key}"
        if len(confs) > 1:
            key = f"c{cf:g}/{key}"
        if len(fuses) > 1:
            key = f"f{fu:g}/{key}"
        if len(clearances) > 1:
            key = f"n{nc}/{key}"
        if len(tiles) > 1:
            key = f"d{dt}/{key}"
        if len(overlaps) > 1:
            key = f"o{ov:g}/{key}"
        if len(cuts) > 1:
            key = f"m{ms:g}/{key}"
        results[key] = {"layout": lay, "prompts": src, "points": p, "mask_threshold": float(thr), "images": n,
                        "conf": float(cf), "fuse_boxes": float(fu), "neg_clearance": int(nc),
                        "det_tile": int(pipe.config.det_tile or 0), "det_overlap": float(ov),
                        "min_mask_score": float(ms), "dropped_boxes": dropped,
                        "det_tiles_per_frame": _det_tiles_per_frame(pipe, samples),
                        "boxes": boxes_used,
                        "fps": n / elapsed if elapsed > 0 else float("inf"),
                        "stage_s": {k: v / max(n, 1) for k, v in stages.items()},
                        **thin.compute(), **box_stats.compute(),
                        "free_frames_with_cracks": free_with_cracks, **_point_summary(point_dist),
                        "dice_crack_frames": _flat(cracked.compute()).get("dice_per_image", float("nan"))
                        if len(cracked) else float("nan"),
                        **{k: float(v) for k, v in _flat(scores).items()},
                        "dtype": pr}
    return {"benchmark": "variants", "data": data, "quick": bool(quick), "weights": models[4],
            "img_size": models[0].img_size, "threads": threads, "fallback": fallback, "mask_threshold": models[8],
            "mask_thresholds": [float(t) for t in thresholds], "precisions": list(precisions), "variants": results,
            "layouts": list(layouts), "machine": describe_machine(torch.device("cpu")), "wall_s": time.perf_counter() - t_start}


def _point_distances(points: np.ndarray, labels: np.ndarray, gt: np.ndarray, acc: dict[int, list[float]]) -> None:
    """Where CMRM's points land: each labelled point's distance (px) to the nearest true crack pixel."""
    dist = cv2.distanceTransform((~gt).astype(np.uint8), cv2.DIST_L2, 5)
    h, w = gt.shape
    for xy, lab in zip(points.reshape(-1, 2), labels.reshape(-1)):
        if lab < 0:
            continue
        x, y = min(max(int(xy[0]), 0), w - 1), min(max(int(xy[1]), 0), h - 1)
        acc[int(lab)].append(float(dist[y, x]))


def _point_summary(acc: dict[int, list[float]]) -> dict[str, float]:
    """Shares of positive points on the crack (within 2 px) and of negative points next to it (within 5 px:
    where a negative point tells the decoder to thin a crack it found rightly)."""
    pos, neg = np.asarray(acc[1]), np.asarray(acc[0])
    nan = float("nan")
    return {"pos_points": int(len(pos)), "neg_points": int(len(neg)),
            "pos_on_crack": float((pos <= 2).mean()) if len(pos) else nan,
            "neg_near_crack": float((neg <= 5).mean()) if len(neg) else nan,
            "neg_median_dist": float(np.median(neg)) if len(neg) else nan}


def _flat(scores) -> dict[str, float]:
    d = scores.to_dict() if hasattr(scores, "to_dict") else dict(scores)
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            for kk, vv in v.items():
                if isinstance(vv, (int, float, np.floating)):
                    out[f"{kk}_{k}"] = float(vv)
        elif isinstance(v, (int, float, np.floating)):
            out[k] = float(v)
    return out


def _det_tiles_per_frame(pipe, samples) -> int:
    """Detector tiles of the first frame (all frames of a set share a size): the sliced detector's
    batch, 1 without slicing."""
    if not samples or not pipe.core.det_tile:
        return 1
    return len(pipe.core.det_tile_grid(samples[0].image.shape[:2]))


def _num(v: dict, key: str, fmt: str) -> str:
    """A variant's figure, or "-" where the report has none (older reports, metrics that need a mask)."""
    x = v.get(key)
    return "-" if x is None else format(x, fmt)


#: the columns of a variants table: header, and the cell of a variant ``v`` of report ``r``
_COLUMNS: list[tuple[str, Any]] = [
    ("layout", lambda v, r: v.get("layout", "paper")), ("dtype", lambda v, r: v.get("dtype", "fp32")),
    ("mask thr", lambda v, r: f"{v.get('mask_threshold', r.get('mask_threshold', 0.0)):g}"),
    ("conf", lambda v, r: _num(v, 'conf', 'g')), ("fuse", lambda v, r: _num(v, "fuse_boxes", "g")),
    ("clearance", lambda v, r: _num(v, "neg_clearance", "g")), ("det tile", lambda v, r: _num(v, "det_tile", "g")),
    ("overlap", lambda v, r: _num(v, "det_overlap", "g")),
    ("min score", lambda v, r: _num(v, "min_mask_score", "g")),
    ("boxes", lambda v, r: v["prompts"]), ("points", lambda v, r: str(v["points"])),
    ("images", lambda v, r: str(v["images"])), ("boxes used", lambda v, r: str(v["boxes"])),
    ("P", lambda v, r: _num(v, 'precision_per_image', '.4f')),
    ("R", lambda v, r: _num(v, 'recall_per_image', '.4f')),
    ("IoU", lambda v, r: _num(v, 'iou_per_image', '.4f')),
    ("Dice", lambda v, r: _num(v, 'dice_per_image', '.4f')),
    ("Dice pooled", lambda v, r: _num(v, 'dice_pooled', '.4f')),
    ("comp. recall", lambda v, r: _num(v, 'component_recall', '.3f')),
    ("width ratio", lambda v, r: _num(v, 'width_ratio', '.2f')),
    ("Dice (crack frames)", lambda v, r: _num(v, 'dice_crack_frames', '.4f')),
    ("box recall", lambda v, r: _num(v, 'box_recall', '.3f')),
    ("boxes/crack", lambda v, r: _num(v, 'boxes_per_crack', '.2f')),
    ("false boxes", lambda v, r: _num(v, 'false_boxes', '.0f')),
    ("free frames w/ cracks", lambda v, r: f"{v.get('free_frames_with_cracks', 0)}/{v.get('free_frames', 0):.0f}"),
    ("+pts on crack", lambda v, r: _num(v, 'pos_on_crack', '.2f')),
    ("-pts near crack", lambda v, r: _num(v, 'neg_near_crack', '.2f')),
    ("FPS", lambda v, r: f"{v['fps']:.3f}"),
    ("s per stage", lambda v, r: " ".join(f"{k} {t:.2f}" for k, t in v.get("stage_s", {}).items())),
]
#: the columns kept even when every variant has the same value (what each row is about)
_ALWAYS = {"boxes", "points", "Dice"}


def tables(report: dict) -> list[Table]:
    """One table, a row per variant. A column whose cell is the same in every row (or empty in
    every row: the report predates it) moves into the title, so the table shows what varies."""
    vs = list(report["variants"].values())
    cells = [[str(f(v, report)) for _, f in _COLUMNS] for v in vs]
    keep, fixed = [], []
    for i, (name, _) in enumerate(_COLUMNS):
        col = {c[i] for c in cells}
        if name in _ALWAYS or len(col) > 1:
            keep.append(i)
        elif col and not col <= {"nan", "0/0", "-", "", "?"}:
            fixed.append(f"{name} {next(iter(col))}")
    title = (f"variants on {report['data']} ({report['weights']} weights, segmenter {report['img_size']} px, "
             f"{report['threads']} threads" + (f"; every row: {', '.join(fixed)}" if fixed else "") + ")")
    return [Table(title, [_COLUMNS[i][0] for i in keep], [[c[i] for i in keep] for c in cells],
                  bold=keep.index(16))]


def table(report: dict) -> str:
    return text(tables(report))


def plot(report: dict, path: str) -> str:
    groups: dict[str, dict[str, float]] = {}
    for v in report["variants"].values():
        thr = f" t{v['mask_threshold']:g}" if len(report.get("mask_thresholds", [])) > 1 else ""
        if len(report.get("precisions", [])) > 1:
            thr += f" {v.get('dtype', 'fp32')}"
        groups.setdefault(f"{v.get('layout', 'paper')}{thr} {v['prompts']} boxes", {})[f"{v['points']} pts"] = v.get("dice_per_image", float("nan"))
    return bar_chart_png(path, f"Dice per variant, {report['data']}", groups, "Dice")


def run_from_args(args) -> int:
    check_json_path(args.json)
    rep = run(args.data, args.points, args.prompts, args.max_images, args.quick, args.random_weights, args.threads,
              args.data_root, progress=not args.no_progress, fallback=args.fallback, layouts=tuple(args.layout),
              thresholds=args.mask_threshold, weights_dir=args.weights, precisions=tuple(args.precision),
              confs=args.conf, fuses=args.fuse_boxes, clearances=args.neg_clearance, det_tiles=args.det_tile,
              det_overlaps=args.det_overlap, mask_scores=args.min_mask_score)
    return finish(args, rep, table, plot)



__all__ = ["run", "table", "tables", "plot", "run_from_args"]
