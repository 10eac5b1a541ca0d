"""``crackess train kernel-head``: the CMRM kernel head, trained with Huber targets and/or soft selection."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("kernel-head", help="train CMRM's StarNet kernel head (Huber and/or soft selection)",
                       description="Cuts enlarged GT-box crops, sweeps every erosion kernel to build Huber targets, "
                                   "trains the head the paper's way and/or end to end, and compares them with a "
                                   "fixed kernel and the oracle on validation crops.")
    p.add_argument("--segmenter", help="EdgeSAM checkpoint used (frozen) to segment images and crops")
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--val", nargs="+", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--mode", choices=["huber", "soft", "both"], default="both")
    p.add_argument("--points", type=int, default=4, choices=[2, 4, 6])
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--img-size", type=int)
    p.add_argument("--max-images", type=int)
    p.add_argument("--max-val-images", type=int)
    p.add_argument("--fixed-kernel", type=int, default=5)
    p.add_argument("--relaxation", choices=["mixture", "centroid"], default="mixture",
                   help="soft selection: mix the refined masks of all kernels, or soft point coordinates")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    # imported when the command runs: `crackess --help` and the other commands start without it
    from ..train.kernel_head import KernelHeadConfig, train_kernel_head

    train_kernel_head(KernelHeadConfig(
        segmenter=args.segmenter, data=args.data, val=args.val, out=args.out, mode=args.mode, points=args.points,
        epochs=args.epochs, lr=args.lr, batch=args.batch, img_size=args.img_size, max_images=args.max_images,
        max_val_images=args.max_val_images, fixed_kernel=args.fixed_kernel, seed=args.seed,
        relaxation=args.relaxation,
        progress=not args.no_progress))
    return 0
