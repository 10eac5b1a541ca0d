"""``crackess bench oracle``: does the decoder listen to points?

On native-scale val windows (the segmenter's input size, cut at the image's
own scale), each window is segmented with its ground-truth box alone, then
again with the box plus ``P`` oracle points drawn from the ground-truth
errors of that first mask (half positive on missed crack, half negative on
false crack; :func:`~crackess.train.prompt_sampling.oracle_points`). A
decoder that learnt what points mean gains several Dice points; one trained
on boxes alone gains nothing. The same check runs at the end of every
training epoch (``val_dice_oracle4`` in ``metrics.json``).
"""

from __future__ import annotations

import time

import torch

from crackess.data.augment import Compose, RandomScaleCrop
from crackess.data.datasets import open_dataset
from crackess.train.segmenter import SegmenterTrainConfig, validate_crops

from .render import Table, text
from .common import check_json_path, describe_machine, set_threads
from .system import bar_chart_png, build_models, finish


def run(data: str = "crack500_448:val", max_images: int | None = None, quick: bool = False,
        random_weights: bool = False, threads: int = 2, data_root=None, points: int = 4) -> dict:
    set_threads(threads)
    max_images = max_images if max_images is not None else (4 if quick else None)
    models = build_models(random_weights)
    seg, source, hr = models.seg, models.source, models.hr
    ds = open_dataset(data, data_root=data_root, transform=Compose([RandomScaleCrop(seg.img_size, scale=(1.0, 1.0))]))
    cfg = SegmenterTrainConfig(data=[], out="", img_size=seg.img_size, max_val=max_images, native_crops=True)
    t0 = time.perf_counter()
    scores = validate_crops(seg, hr, ds, cfg, torch.device("cpu"), points=points)
    box, orc = scores.get("val_dice_per_image", float("nan")), scores.get(f"val_dice_oracle{points}", float("nan"))
    return {"benchmark": "oracle", "data": data, "quick": bool(quick), "weights": source, "img_size": seg.img_size,
            "hr_head": hr is not None, "points": points, "crops": scores.get("val_crops", 0),
            "dice_box": box, "dice_oracle": orc, "gain": orc - box, "threads": threads,
            "machine": describe_machine(torch.device("cpu")), "wall_s": time.perf_counter() - t0}


def tables(report: dict) -> list[Table]:
    title = (f"oracle points on {report['data']}: {report['crops']} native-scale {report['img_size']} px windows "
             f"({report['weights']} weights, high-resolution head: {report['hr_head']})")
    return [Table(title, ["box only", f"box + {report['points']} oracle points", "gain"],
                  [[f"{report['dice_box']:.4f}", f"{report['dice_oracle']:.4f}", f"{report['gain']:+.4f}"]], bold=2)]


def table(report: dict) -> str:
    return text(tables(report))


def plot(report: dict, path: str) -> str:
    return bar_chart_png(path, f"Oracle points, {report['data']}",
                         {"Dice": {"box": report["dice_box"], f"box + {report['points']} pts": report["dice_oracle"]}},
                         "Dice")


def run_from_args(args) -> int:
    check_json_path(args.json)
    rep = run(args.data, args.max_images, args.quick, args.random_weights, args.threads, args.data_root,
              args.points)
    return finish(args, rep, table, plot)



__all__ = ["run", "table", "tables", "plot", "run_from_args"]
