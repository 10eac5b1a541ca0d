"""``crackess train mask-score``: the per-box mask-quality score that drops boxes on no crack."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("mask-score", help="train the mask-quality score that drops detector boxes on no crack",
                       description="Runs the shipped (or --weights-dir) detector and segmenter once over the "
                                   "training frames, caches every segmenter tile the score reads (its grey image, "
                                   "its final crack probability and its ground truth), trains the score head on "
                                   "the cache, chooses min_mask_score on held-out training frames, and writes "
                                   "OUT/mask_score.pt (docs/finetuning.md).")
    p.add_argument("--data", nargs="+", required=True, help="training sets, e.g. paveseg_preview:train")
    p.add_argument("--val", nargs="*", default=[], help="sets to report on (they choose nothing)")
    p.add_argument("--out", required=True, help="run folder (cache/, last.pt, metrics.csv, report.json)")
    p.add_argument("--weights-dir", help="packed weights whose detector and segmenter make the boxes "
                                         "(default: the shipped ones)")
    p.add_argument("--conf", type=float, default=0.05,
                   help="detector confidence on training frames (below the pipeline's: near-misses are negatives)")
    p.add_argument("--no-flip", action="store_true", help="do not add each frame's mirror image")
    p.add_argument("--no-markings", action="store_true", help="do not add a copy with painted road markings")
    p.add_argument("--no-joints", action="store_true", help="do not add a copy with slab joints cut across it")
    p.add_argument("--width", type=int, default=16, help="the head's width (channels of its first layer)")
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--batch", type=int, default=16, help="tiles per step")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt (same settings only)")
    p.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    p.add_argument("--holdout", type=float, default=0.2, help="share of training frames that choose the cut")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    # imported when the command runs: `crackess --help` and the other commands start without it
    import torch

    from ..errors import InputError
    from ..train.mask_score import MaskScoreConfig, train_mask_score

    if args.threads is not None:
        if args.threads < 1:
            raise InputError(f"--threads must be at least 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    train_mask_score(MaskScoreConfig(
        data=list(args.data), out=args.out, val=list(args.val), weights_dir=args.weights_dir, conf=args.conf,
        flip=not args.no_flip, markings=not args.no_markings, joints=not args.no_joints, width=args.width,
        epochs=args.epochs, lr=args.lr, weight_decay=args.weight_decay, batch=args.batch, holdout=args.holdout,
        resume=args.resume, seed=args.seed, progress=not args.no_progress))
    return 0
