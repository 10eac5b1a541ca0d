"""Tensor CMRM against the paper's reference on real crack crops.

Same as ``crackess bench cmrm``; run ``python benchmarks/bench_cmrm.py --help``.
The logic lives in :mod:`crackess.bench.cmrm`.
"""

import sys
from pathlib import Path

try:
    from crackess.bench.cmrm import main
except ModuleNotFoundError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from crackess.bench.cmrm import main

if __name__ == "__main__":
    raise SystemExit(main())
