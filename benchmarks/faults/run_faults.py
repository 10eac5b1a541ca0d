"""Long fault-injection run of ``crackess inspect``: many kill -9 / resume rounds; writes a JSON report.

    OMP_NUM_THREADS=1 nice -n 19 python benchmarks/faults/run_faults.py --data DATA_DIR --kills 20 --out faults.json

DATA_DIR holds ``uav_crack_kaggle/images``. Frames are small stitched crops
plus corrupt files; weights are tiny random models. The quick version of
each check is in ``tests/faults``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from tests.faults import harness as H  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="dataset folder holding uav_crack_kaggle/images")
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--bad", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="faults_report.json")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        weights = H.make_weights(d / "w")
        keys = H.make_frames(Path(args.data), d / "frames", args.frames, args.bad, args.seed)
        ref, out = d / "ref", d / "out"
        r = H.run_to_end(H.inspect_argv(d / "frames", ref, weights), timeout=3600)
        assert r.returncode == 0, r.stderr
        argv_ = H.inspect_argv(d / "frames", out, weights)
        k = H.run_with_kills(argv_, out, args.kills, np.random.default_rng(args.seed))
        r = H.run_to_end(argv_, timeout=3600)
        v = H.verify(d / "frames", out, keys)
        same = H.masks(out, keys["good"]) == H.masks(ref, keys["good"])
        report = {"frames_good": len(keys["good"]), "frames_corrupt": len(keys["bad"]), **k,
                  "final_rc": r.returncode, "outputs_lost": v["lost"], "outputs_corrupt": v["corrupt"],
                  "problems": v["problems"], "masks_equal_to_uninterrupted_run": same}
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 0 if not v["problems"] and same else 1


if __name__ == "__main__":
    raise SystemExit(main())
