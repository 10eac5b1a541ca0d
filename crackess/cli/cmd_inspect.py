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
    p.add_argument("--rank", type=int, help="run only this share of the folder (with --world-size), no process group")
    p.add_argument("--world-size", type=int, help="number of shares the folder is split into")
    add_pipeline_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    # imported when the command runs: `crackess --help` and the other commands start without it
    from ..inspect.distributed import finish, inspect_sharded, local_device, resolve_shard

    shard = resolve_shard(args.rank, args.world_size)
    try:
        args.device = local_device(args.device)
        pipe = build_pipeline(args)
        c = inspect_sharded(pipe, args.folder, args.out, shard, mm_per_px=args.mm_per_px,
                            progress=not args.no_progress)
    finally:
        finish(shard)
    who = f"rank {shard.rank} of {shard.world}: " if shard.world > 1 else ""
    print(f"{who}inspected {c['ok']} image(s), {c['error']} error(s), {c['skipped']} already done, of {c['total']}")
    if shard.world > 1:
        print("merged the manifest parts into manifest.jsonl" if c["merged"] else
              "manifest parts not all complete yet: rerun the missing ranks (--rank R --world-size W)")
    return 0
