"""Same as ``crackess bench speed``; run ``python benchmarks/bench_speed.py --help``.
The logic lives in :mod:`crackess.bench.speed`.
"""

import sys
from pathlib import Path

try:
    from crackess.bench.speed import main
except ModuleNotFoundError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from crackess.bench.speed import main

if __name__ == "__main__":
    raise SystemExit(main())
