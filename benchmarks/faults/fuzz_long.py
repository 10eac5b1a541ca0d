"""Long fuzz run of the public entry points; writes a JSON report.

Same strategies and property as the quick suite in ``tests/fuzz`` (see
``tests/fuzz/cases.py``), many more cases. A case that breaks the property
is recorded (input recipe and message) and the run goes on.

    OMP_NUM_THREADS=1 nice -n 19 python benchmarks/faults/fuzz_long.py --cases 1000 --out fuzz_report.json

``--only pipeline,read_image`` limits the entry points.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from tests.fuzz import cases as C  # noqa: E402

ENTRY_POINTS = ["pipeline", "predictor", "checkpoint", "read_image"]


def _short(x, limit=300) -> str:
    if isinstance(x, np.ndarray):
        return f"ndarray(shape={x.shape}, dtype={x.dtype})"
    if isinstance(x, torch.Tensor):
        return f"tensor(shape={tuple(x.shape)}, dtype={x.dtype})"
    s = repr(x)
    return s if len(s) <= limit else s[:limit] + "..."


class Tally:
    def __init__(self):
        self.n = 0
        self.outcomes = collections.Counter()
        self.failures: list[dict] = []
        self.signatures = collections.Counter()  # every violation, by the start of its message

    def record(self, fn, *inputs):
        self.n += 1
        try:
            self.outcomes[fn()] += 1
        except C.PropertyViolation as exc:
            self.outcomes["VIOLATION"] += 1
            self.signatures[str(exc)[:90]] += 1
            if len(self.failures) < 50:
                self.failures.append({"inputs": [_short(i) for i in inputs], "problem": str(exc)[:500]})
        except Exception:  # noqa: BLE001 - a bug in the harness itself: keep it visible
            self.outcomes["HARNESS"] += 1
            if len(self.failures) < 50:
                self.failures.append({"inputs": [_short(i) for i in inputs], "harness": traceback.format_exc()[-800:]})

    def report(self) -> dict:
        return {"cases": self.n, "outcomes": dict(self.outcomes), "violations": self.outcomes["VIOLATION"],
                "violation_kinds": dict(self.signatures.most_common()), "failures": self.failures}


def _settings(n):
    return settings(max_examples=n, deadline=None, database=None, phases=[Phase.generate],
                    suppress_health_check=list(HealthCheck))


def run_pipeline(n, tmp):
    from crackess.detect import YOLOv8
    from crackess.pipeline import Pipeline
    from crackess.segment import EdgeSAM

    torch.manual_seed(0)
    pipes = [Pipeline(EdgeSAM(img_size=64).eval(), YOLOv8(scale="n", nc=1).eval(), points=p, max_boxes=4,
                      det_imgsz=64) for p in (0, 2)]
    t = Tally()

    @_settings(n)
    @given(C.images(), C.boxes(), st.integers(0, 1))
    def body(image, bxs, which):
        t.record(lambda: C.check_pipeline(pipes[which], image, bxs), image, bxs, which)

    body()
    return t.report()


def run_predictor(n, tmp):
    from crackess.segment import EdgeSAM, SamPredictor

    torch.manual_seed(0)
    pred = SamPredictor(EdgeSAM(img_size=64).eval())
    pred.set_image(np.random.default_rng(0).integers(0, 256, (32, 40, 3), dtype=np.uint8))
    t = Tally()

    @_settings(n)
    @given(C.point_prompts())
    def body(p):
        coords, labels, batch = p
        t.record(lambda: C.check_predictor(pred, coords, labels, batch), coords, labels, batch)

    body()
    return t.report()


def run_checkpoint(n, tmp):
    good = C.small_checkpoints(tmp / "good")
    raw = {k: p.read_bytes() for k, p in good.items()}
    loads = C.loaders()
    t = Tally()
    counter = [0]

    @_settings(n)
    @given(C.checkpoint_mutations())
    def body(m):
        src, loader, mut, seed = m
        counter[0] += 1
        marker = tmp / f"marker{counter[0]}"
        path = tmp / f"case{counter[0] % 8}.pt"
        path.write_bytes(C.mutate_checkpoint(raw[src], mut, seed, good[src], marker))
        t.record(lambda: C.check_checkpoint(loads[loader], path, marker), m)

    body()
    return t.report()


def run_read_image(n, tmp):
    t = Tally()

    @_settings(n)
    @given(C.image_files())
    def body(f):
        name, data, max_pixels = f
        path = tmp / name
        path.write_bytes(data)
        try:
            t.record(lambda: C.check_read_image(path, max_pixels), name, len(data), max_pixels)
        finally:
            path.unlink()

    body()
    return t.report()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=1000, help="cases per entry point")
    ap.add_argument("--only", default=",".join(ENTRY_POINTS), help="comma-separated entry points")
    ap.add_argument("--out", default="fuzz_report.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    report = {"cases_per_entry_point": args.cases, "torch": torch.__version__, "entry_points": {}}
    with tempfile.TemporaryDirectory() as d:
        for name in args.only.split(","):
            t0 = time.perf_counter()
            sub = Path(d) / name
            sub.mkdir()
            r = globals()[f"run_{name}"](args.cases, sub)
            r["seconds"] = round(time.perf_counter() - t0, 1)
            report["entry_points"][name] = r
            print(f"{name}: {r['cases']} cases, {r['violations']} violations, {r['outcomes']}", flush=True)
            Path(args.out).write_text(json.dumps(report, indent=2))
    bad = sum(r["violations"] + r["outcomes"].get("HARNESS", 0) for r in report["entry_points"].values())
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
