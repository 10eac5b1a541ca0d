"""``crackess inspect FOLDER --out DIR``: resumable batch inspection of a whole folder."""

from __future__ import annotations

from ._pipe import add_pipeline_args, build_pipeline


def register(sub) -> None:
    p = sub.add_parser("inspect", help="inspect every image of a folder (resumable); manifest and summary",
                       description="Writes results/<name>_{mask,overlay}.png and .json per image, manifest.jsonl "
                                   "(one line per image, errors included) and summary.csv/png. Rerun the same "
                                   "command after a crash: finished images are skipped.")
    p.add_argument("folder")
    p.add_argument("--out", required=True)
    add_pipeline_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..pipeline.outputs import inspect_folder

    pipe = build_pipeline(args)
    c = inspect_folder(pipe, args.folder, args.out, mm_per_px=args.mm_per_px, progress=not args.no_progress)
    print(f"inspected {c['ok']} image(s), {c['error']} error(s), {c['skipped']} already done, of {c['total']}")
    return 0
