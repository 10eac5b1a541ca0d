"""Run one benchmark from a checkout: ``python benchmarks/run.py NAME [options]``.

The same as ``crackess bench NAME [options]`` (``python benchmarks/run.py --help`` lists the
names; ``python benchmarks/run.py speed --help`` one benchmark's options). Works without
``pip install -e .`` by putting the checkout on the path.
"""

import sys
from pathlib import Path

try:
    from crackess.cli.main import main
except ModuleNotFoundError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from crackess.cli.main import main

if __name__ == "__main__":
    raise SystemExit(main(["bench", *sys.argv[1:]]))
