"""``crackess report INSPECTION_DIR``: one static HTML page for an inspection run."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("report", help="write an HTML report (summary, sortable frame table, crack view) of an "
                                      "inspection folder",
                       description="Reads the --out folder of `crackess inspect` and writes report.html with a "
                                   "report_files/ folder beside it: no server, no internet; open it from a USB "
                                   "stick.")
    p.add_argument("folder", help="the --out folder of a crackess inspect run")
    p.add_argument("--out", help="the page (default: FOLDER/report.html)")
    p.add_argument("--thumb-px", type=int, default=240, help="thumbnail width in pixels")
    p.add_argument("--view-px", type=int, default=1280, help="frame view width in pixels")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    # imported when the command runs: `crackess --help` and the other commands start without it
    from ..inspect.report import write_report

    info = write_report(args.folder, args.out, thumb_px=args.thumb_px, view_px=args.view_px,
                        progress=not args.no_progress)
    print(f"wrote {info.path} ({info.html_bytes / 1e6:.2f} MB page): {info.frames} frame(s), "
          f"{info.with_cracks} with cracks, {info.errors} error(s), in {info.seconds:.1f} s")
    for note in info.notes:
        print(f"note: {note}")
    return 0
