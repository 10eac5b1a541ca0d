"""Binary elliptical erosion: kornia's engines, a conv2d count and crackess, for speed, memory,
exactness against ``cv2.erode`` and ONNX size.

Same as ``crackess bench morphology``; run ``python benchmarks/bench_morphology.py --help``.
The logic lives in :mod:`crackess.bench.morphology`.
"""

import sys
from pathlib import Path

try:
    from crackess.bench.morphology import main
except ModuleNotFoundError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from crackess.bench.morphology import main

if __name__ == "__main__":
    raise SystemExit(main())
