"""Same as ``crackess bench memory``; run ``python benchmarks/bench_memory.py --help``.
The logic lives in :mod:`crackess.bench.memory`.
"""

import sys
from pathlib import Path

try:
    from crackess.bench.memory import main
except ModuleNotFoundError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from crackess.bench.memory import main

if __name__ == "__main__":
    raise SystemExit(main())
