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
    from ..errors import DataError
    from ..inspect.distributed import finish, inspect_sharded, local_device, resolve_shard
    from ..inspect.folder import IMAGE_SUFFIXES
    from ..inspect.report import write_report

    shard = resolve_shard(args.rank, args.world_size)
    try:
        args.device = local_device(args.device)
        pipe = build_pipeline(args)
        # every rank checks the folder's settings (a rank rerun alone must not mix them); under
        # torchrun rank 0 goes first, so the others compare with the record it wrote
        if shard.group and shard.rank != 0:
            _barrier()                  # wait for rank 0's record
        write_run_file(args, pipe)
        if shard.group and shard.rank == 0:
            _barrier()
        c = inspect_sharded(pipe, args.folder, args.out, shard, mm_per_px=args.mm_per_px,
                            progress=not args.no_progress)
    finally:
        finish(shard)
    who = f"rank {shard.rank} of {shard.world}: " if shard.world > 1 else ""
    redone = c.get("redone") or {}
    why = ", ".join(f"{n} {reason}" for reason, n in sorted(redone.items()))
    print(f"{who}inspected {c['ok']} image(s), {c['error']} error(s), {c['skipped']} already done (checked), of "
          f"{c['total']}" + (f"; redone: {why}" if why else ""))
    for sub in c.get("skipped_run_folders") or ():
        print(f"note: skipped {sub}: it holds a crackess run, not frames")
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


def _barrier() -> None:
    import torch.distributed as dist  # only under torchrun: a plain run never initialises it

    dist.barrier()


def write_run_file(args, pipe) -> None:
    """``OUT/run.json``: what the report shows as the run's settings, weights and source folder."""
    # imported when the command runs: `crackess --help` and the other commands start without it
    import dataclasses
    import os
    from pathlib import Path

    from .._files import ensure_writable_dir
    from .._version import __version__
    from ..errors import DataError
    from ..inspect.folder import _check_out_outside, image_key, start_run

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
    run = {"crackess": __version__, "folder": "/" + image_key(folder, Path("/")),
           "settings": settings, "weights": weights, "mm_per_px": args.mm_per_px}
    out = ensure_writable_dir(Path(args.out))
    moved = start_run(out, run, new_settings=bool(getattr(args, "new_settings", False)))
    if moved:
        print(f"--new-settings: the earlier results moved to {out / moved}")
