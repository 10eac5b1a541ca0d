"""The ``crackess`` command.

Every sub-command lives in its own module ``crackess/cli/cmd_<name>.py``
that defines ``register(subparsers)``; the module adds its parser and sets
``func`` (``args -> int``) as the parser default. Modules are found at start-up, so
adding a command touches no shared file.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
import traceback

from .._version import __version__
from ..errors import CrackessError
from ..runtime import tune_from_env
from . import __path__ as cli_path

DEBUG_ENV = "CRACKESS_DEBUG"   # set to 1 to see the traceback of an unexpected failure


class _Parser(argparse.ArgumentParser):
    """argparse, but a bad flag is one line and exit status 1, like every other failure (its
    sub-command parsers are of this class too: argparse builds them from the parent's)."""

    def error(self, message: str):
        self.exit(1, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="crackess", description="Concrete crack detection and segmentation.")
    parser.add_argument("--version", action="version", version=f"crackess {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(cli_path), key=lambda m: m.name):
        if info.name.startswith("cmd_"):
            mod = importlib.import_module(f"{__package__}.{info.name}")
            mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CrackessError as exc:
        print(f"crackess {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"crackess {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - a command line prints one line, never a traceback
        if os.environ.get(DEBUG_ENV):
            traceback.print_exc()
        first = (str(exc).strip().splitlines() or [""])[0][:300]
        print(f"crackess {args.command}: unexpected error: {type(exc).__name__}: {first} "
              f"(set {DEBUG_ENV}=1 for the traceback, and please report it)", file=sys.stderr)
        return 1


def entry() -> int:
    """The ``crackess`` console command: :func:`main` in a process whose allocator is tuned for a
    stream of frames (:func:`crackess.runtime.tune_allocator`; ``CRACKESS_TUNE_MALLOC=0`` keeps the
    C library's defaults). :func:`main` itself changes nothing process-wide, so code and tests can
    call it freely."""
    tune_from_env()
    return main()


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(entry())
