"""``crackess inspect FOLDER --out DIR``: resumable batch inspection of a whole folder.

Under ``torchrun`` (or with ``--rank``/``--world-size``) the folder is split
across processes; see :mod:`crackess.inspect.distributed` and docs/reliability.md.
"""

from __future__ import annotations

from ._pipe import add_pipeline_args, build_pipeline


def register(sub) -> None:
    p = sub.add_parser("inspect", help="inspect every image of a folder (resumable); manifest and summary",
                       description="Writes results/<name>_{mask,overlay}.png and .json per image, manifest.jsonl "
                                   "(one line per image, errors included) and summary.csv/png. Rerun the same "
                                   "command after a crash: finished images are skipped. Under torchrun the "
                                   "folder is split across ranks (rank r takes the sorted images r::world); "
                                   "rerun one dead rank alone with --rank R --world-size W.")
    p.add_argument("folder")
    p.add_argument("--out", required=True)
    p.add_argument("--report", action="store_true",
                   help="write OUT/report.html at the end (the same as `crackess report OUT`)")
    p.add_argument("--rank", type=int, help="run only this share of the folder (with --world-size), no process group")
    p.add_argument("--world-size", type=int, help="number of shares the folder is split into")
    p.add_argument("--new-settings", action="store_true",
                   help="OUT holds results made with other settings or weights: move them to "
                        "OUT/superseded-<time>/ and start over (without it such a run is refused)")
    add_pipeline_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    # imported when the command runs: `crackess --help` and the other commands start without it
    from pathlib import Path

    from ..errors import DataError
    from ..inspect.distributed import finish, inspect_sharded, local_device, resolve_shard
    from ..inspect.folder import IMAGE_SUFFIXES
    from ..inspect.report import write_report

    shard = resolve_shard(args.rank, args.world_size)
    try:
        args.device = local_device(args.device)
        pipe = build_pipeline(args)
        # every rank checks the folder's record, under the folder's lock, before it writes there
        # (a rank rerun alone must not mix settings); under torchrun rank 0 goes first
        c = inspect_sharded(pipe, args.folder, args.out, shard, mm_per_px=args.mm_per_px,
                            progress=not args.no_progress, run=run_record(args, pipe),
                            new_settings=bool(getattr(args, "new_settings", False)))
    finally:
        finish(shard)
    if c.get("superseded"):
        print(f"--new-settings: the earlier results moved to {Path(args.out) / c['superseded']}")
    who = f"rank {shard.rank} of {shard.world}: " if shard.world > 1 else ""
    redone = c.get("redone") or {}
    why = ", ".join(f"{n} {reason}" for reason, n in sorted(redone.items()))
    print(f"{who}inspected {c['ok']} image(s), {c['error']} error(s), {c['skipped']} already done (checked), of "
          f"{c['total']}" + (f"; redone: {why}" if why else ""))
    for sub in c.get("skipped_run_folders") or ():
        print(f"note: skipped {sub}: it holds a crackess run, not frames")
    for note in c.get("notes") or ():
        print(f"note: {note}")
    if shard.world > 1:
        print("merged the manifest parts into manifest.jsonl" if c["merged"] else
              "manifest parts not all complete yet: rerun the missing ranks (--rank R --world-size W)")
    if c["total"] == 0 and shard.world == 1:
        raise DataError(f"no images found in {args.folder} (looked for {', '.join(sorted(IMAGE_SUFFIXES))})")
    if args.report and (shard.world == 1 or c.get("merged")):
        info = write_report(args.out, progress=not args.no_progress)
        print(f"wrote {info.path} ({info.html_bytes / 1e6:.2f} MB page)")
    # a run whose frames all failed did not succeed (frames done before count: they are checked)
    return 1 if c["error"] and not (c["ok"] or c["skipped"]) else 0


def weight_files(args) -> dict:
    """The weight files ``build_pipeline(args)`` loads, by part: the flags' files, and without
    ``--segmenter`` the shipped files of every part no flag replaces (as ``Pipeline.from_pretrained``
    picks them)."""
    # imported when the command runs: `crackess --help` and the other commands start without it
    from pathlib import Path

    from ..pipeline.chain import SHIPPED, WEIGHTS_DIR

    given = {"segmenter": args.segmenter, "detector": args.detector, "kernel_head": args.kernel_head,
             "lora": args.lora, "hr_head": args.hr_head, "mask_score": getattr(args, "mask_score", None)}
    used = {k: Path(v) for k, v in given.items() if v}
    if not args.segmenter:
        for part, name in SHIPPED.items():
            if part not in used and (WEIGHTS_DIR / name).is_file():
                used[part] = WEIGHTS_DIR / name
    return used


def run_record(args, pipe) -> dict:
    """What ``OUT/run.json`` records and a resume compares: the settings, the weights (their paths
    and each file's SHA-256, so a file replaced at the same path is seen), the scale and the input
    folder. Writes nothing: the run writes it under the folder's lock."""
    # imported when the command runs: `crackess --help` and the other commands start without it
    import dataclasses
    import os
    from pathlib import Path

    from .._version import __version__
    from ..errors import DataError
    from ..inspect.folder import _check_out_outside, image_key
    from ..inspect.runfile import weight_files_record

    if not Path(args.folder).is_dir():
        raise DataError(f"input folder not found or not a folder: {args.folder}")
    _check_out_outside(Path(args.folder), Path(args.out))   # before anything is written
    settings = {k: (v if isinstance(v, (bool, int, float, str, type(None))) else str(v))
                for k, v in dataclasses.asdict(pipe.config).items()}
    weights = {k: (os.path.abspath(v) if v else "shipped") for k, v in
               (("segmenter", args.segmenter), ("detector", args.detector), ("kernel_head", args.kernel_head),
                ("lora", args.lora), ("hr_head", args.hr_head))}
    folder = Path(args.folder).resolve()
    # escaped like image keys: a folder name that is not UTF-8 stays one-to-one and valid JSON
    return {"crackess": __version__, "folder": "/" + image_key(folder, Path("/")),
            "settings": settings, "weights": weights, "weight_files": weight_files_record(weight_files(args)),
            "mm_per_px": args.mm_per_px}
