"""``crackess train mask-score``: the per-box mask-quality score that drops boxes on no crack."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("mask-score", help="train the mask-quality score that drops detector boxes on no crack",
                       description="Runs the shipped (or --weights-dir) detector and segmenter once over the "
                                   "training frames, caches every detector box's features and target (the Dice "
                                   "of its mask with the true cracks inside it), trains the score head on the "
                                   "cache, chooses min_mask_score on held-out training frames, and writes "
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
    p.add_argument("--scalar-only", action="store_true", help="read the scalar features only, not the embeddings")
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--epochs", type=int, default=200)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=1e-2)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--holdout", type=float, default=0.2, help="share of training frames that choose the cut")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    # imported when the command runs: `crackess --help` and the other commands start without it
    from ..train.mask_score import MaskScoreConfig, train_mask_score

    train_mask_score(MaskScoreConfig(
        data=list(args.data), out=args.out, val=list(args.val), weights_dir=args.weights_dir, conf=args.conf,
        flip=not args.no_flip, markings=not args.no_markings, joints=not args.no_joints,
        embeddings=not args.scalar_only, hidden=args.hidden, epochs=args.epochs, lr=args.lr,
        weight_decay=args.weight_decay, batch=args.batch, holdout=args.holdout, seed=args.seed,
        progress=not args.no_progress))
    return 0
