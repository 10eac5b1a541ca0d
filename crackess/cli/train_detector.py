"""``crackess train detector --data <set>...``: train the YOLOv8 crack detector from masks."""

from __future__ import annotations

import argparse


def register(tsub) -> None:
    p = tsub.add_parser(
        "detector", help="train the YOLOv8 crack detector on mask datasets",
        description="Train a YOLOv8 detector on crack datasets with pixel masks; boxes are derived from the "
                    "masks. A bare set name uses its train split (and its val split for evaluation).")
    p.add_argument("--data", nargs="+", required=True, metavar="SET",
                   help="dataset specs: a set name in ../shared/data, 'name:split', or a folder path")
    p.add_argument("--val", nargs="*", default=None, metavar="SET",
                   help="validation specs (default: the val splits of --data; give none to skip)")
    p.add_argument("--out", default="runs/detector", help="output folder for last.pt / best.pt")
    p.add_argument("--scale", default="n", choices=["n", "s", "m", "l", "x"])
    p.add_argument("--imgsz", type=int, default=640, help="square training size (multiple of 32)")
    p.add_argument("--epochs", type=int, default=50)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--weight-decay", type=float, default=5e-4)
    p.add_argument("--warmup-steps", type=int, default=100)
    p.add_argument("--weights", default=None, help="initial weights (best.pt, state dict or crackess file)")
    p.add_argument("--resume", default=None, metavar="LAST_PT", help="continue a run from its last.pt")
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many optimizer steps")
    p.add_argument("--limit", type=int, default=None, help="use only the first N training images")
    p.add_argument("--val-limit", type=int, default=None, help="use only the first N validation images")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--data-root", default=None, help="folder holding the named sets (default: ../shared/data)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--negatives", type=float, default=0.0, metavar="P",
                   help="replace this fraction of training images by a crack-free window of them, mirror-tiled to "
                        "full size, with no boxes (the sets hold no crack-free images; default 0)")
    p.add_argument("--markings", type=float, default=0.0, metavar="P",
                   help="paint road-marking bands on this fraction of training images (hard negatives; default 0)")
    p.add_argument("--crop", type=int, default=0, metavar="PX",
                   help="cut a random window of about PX pixels at native scale out of every image larger than "
                        "it, as the sliced detector sees a frame (use the detector's tile, e.g. 448; default 0: "
                        "whole images)")
    p.add_argument("--keep-epochs", action="store_true",
                   help="also keep every epoch's weights as epoch_<n>.pt, to choose one later on full frames")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    # imported when the command runs: `crackess --help` and the other commands start without it
    import torch

    from ..train.detector import DetectorTrainConfig, train_detector

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = DetectorTrainConfig(
        data=list(args.data), val=args.val, out=args.out, scale=args.scale, imgsz=args.imgsz, epochs=args.epochs,
        batch=args.batch, lr=args.lr, weight_decay=args.weight_decay, warmup_steps=args.warmup_steps,
        seed=args.seed, weights=args.weights, augment=not args.no_augment, max_steps=args.max_steps,
        limit=args.limit, val_limit=args.val_limit, progress=not args.no_progress, negatives=args.negatives,
        markings=args.markings, crop=args.crop, keep_epochs=args.keep_epochs)
    res = train_detector(cfg, resume=args.resume, data_root=args.data_root)
    last = res.history[-1] if res.history else None
    if last is not None:
        line = f"done: {res.steps} steps, last loss {last.loss:.4f}"
        if last.ap50 is not None:
            line += f", val AP50 {last.ap50:.4f}, recall {last.recall:.4f}"
        print(line)
    print(f"checkpoints: {res.last}" + (f", {res.best}" if res.best else ""))
    return 0
