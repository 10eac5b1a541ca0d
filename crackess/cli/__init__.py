"""Command-line interface; see :mod:`crackess.cli.main`."""
