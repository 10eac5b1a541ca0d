"""``crackess eval``: segmentation scores and FPS on a dataset split."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("eval", help="precision / recall / IoU / Dice and FPS of a segmenter on a dataset",
                       description="Evaluate a segmenter with ground-truth box prompts (the paper's protocol). "
                                   "Prints per-image mean and pooled scores; --json writes them.")
    p.add_argument("--segmenter", help="EdgeSAM checkpoint (official or crackess); random weights if absent")
    p.add_argument("--lora", help="ConvLoRA adapter file to apply on top of --segmenter")
    p.add_argument("--data", nargs="+", required=True, help="e.g. uav_crack_kaggle:val")
    p.add_argument("--prompts", choices=["gt", "detector"], default="gt",
                   help="gt: bounding boxes of the ground-truth cracks (the paper's protocol); "
                        "detector: boxes from --detector")
    p.add_argument("--detector", help="YOLOv8 weights for --prompts detector")
    p.add_argument("--conf", type=float, default=0.25, help="detector confidence threshold")
    p.add_argument("--max-boxes", type=int, default=32)
    p.add_argument("--img-size", type=int, help="model input side (default: the checkpoint's, else 1024)")
    p.add_argument("--max-images", type=int)
    p.add_argument("--json", help="write the full report here")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    # imported when the command runs: `crackess --help` and the other commands start without it
    from .._checks import check_device
    from .._files import atomic_write_bytes, to_json
    from ..errors import InputError
    from ..data.datasets import open_dataset
    from ..segment import EdgeSAM
    from ..train.evaluate import evaluate_segmenter

    device = check_device(args.device, "--device")
    if args.max_images is not None and args.max_images < 1:
        raise InputError(f"--max-images must be at least 1, got {args.max_images}")
    if not 0.0 <= args.conf <= 1.0:
        raise InputError(f"--conf must be in [0, 1], got {args.conf}")
    if args.max_boxes < 1:
        raise InputError(f"--max-boxes must be at least 1, got {args.max_boxes}")
    if args.detector and args.prompts != "detector":
        raise InputError("--detector applies only with --prompts detector (the default, gt, uses the "
                         "ground-truth boxes)")
    if args.lora and not args.segmenter:
        raise InputError("--lora needs --segmenter: the adapters are merged into that checkpoint")
    if args.segmenter:
        model = EdgeSAM.from_checkpoint(args.segmenter, img_size=args.img_size)
    else:
        print("warning: no --segmenter given; evaluating random weights", flush=True)
        model = EdgeSAM(img_size=args.img_size or 1024)
    if args.lora:
        # imported when the command runs: `crackess --help` and the other commands start without it
        from ..layers.lora import load_lora_adapters

        load_lora_adapters(model.image_encoder, args.lora)
    model.to(device).eval()
    ds = open_dataset(args.data)
    prompt_fn = None
    if args.prompts == "detector":
        # imported when the command runs: `crackess --help` and the other commands start without it
        from ..train.evaluate import detector_prompts

        if not args.detector:
            raise InputError("--prompts detector needs --detector WEIGHTS")
        # imported when the command runs: `crackess --help` and the other commands start without it
        from ..detect import YOLOv8

        prompt_fn = detector_prompts(YOLOv8.from_checkpoint(args.detector).to(device), conf=args.conf,
                                     max_boxes=args.max_boxes)
    rep = evaluate_segmenter(model, ds, prompt_fn=prompt_fn, prompts=args.prompts, max_images=args.max_images,
                             progress=not args.no_progress)
    print(rep.table())
    if args.json:
        atomic_write_bytes(args.json, to_json(rep.to_dict(), indent=1, nonfinite="null").encode())
    return 0
