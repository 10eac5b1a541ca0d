"""``crackess train <what>``: each trainer registers from ``crackess/cli/train_<what>.py``."""

from __future__ import annotations

import importlib
import pkgutil


def register(sub) -> None:
    p = sub.add_parser("train", help="train a detector, a segmenter (ConvLoRA) or the CMRM kernel head")
    tsub = p.add_subparsers(dest="what", metavar="WHAT")
    # imported when the command runs: `crackess --help` and the other commands start without it
    from . import __path__ as cli_path

    for info in sorted(pkgutil.iter_modules(cli_path), key=lambda m: m.name):
        if info.name.startswith("train_"):
            importlib.import_module(f"{__package__}.{info.name}").register(tsub)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
