"""Same as ``crackess bench efficiency``; run ``python benchmarks/bench_efficiency.py --help``.
The logic lives in :mod:`crackess.bench.efficiency`.
"""

import sys
from pathlib import Path

try:
    from crackess.bench.efficiency import main
except ModuleNotFoundError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from crackess.bench.efficiency import main

if __name__ == "__main__":
    raise SystemExit(main())
