"""The ``crackess`` command.

Every sub-command lives in its own module ``crackess/cli/cmd_<name>.py``
that defines ``register(subparsers)``; the module adds its parser and sets
``func`` (``args -> int``) as the parser default. Modules are found at start-up, so
adding a command touches no shared file.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from ..errors import CrackessError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="crackess", description="Concrete crack detection and segmentation.")
    # imported when the command runs: `crackess --help` and the other commands start without it
    from .._version import __version__

    parser.add_argument("--version", action="version", version=f"crackess {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # imported when the command runs: `crackess --help` and the other commands start without it
    from . import __path__ as cli_path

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


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
