"""How a 5,000-frame inspection report scales: page size, time to write it, time to open it.

    python benchmarks/report_scale.py [--frames 5000] [--source out/demo_inspection]

Synthetic, and says so: the frames are one inspection's results (``make demo`` writes
``out/demo_inspection``) repeated, each copy a row of its own pointing at the same result files.
Opening is timed with headless Chromium (``--dump-dom`` after the page's script has built the
table), next to a blank page in the same run; it is skipped where Chromium is not installed.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crackess.inspect.report import write_report  # noqa: E402


def _open_s(chromium: str, url: str, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        subprocess.run([chromium, "--headless=new", "--no-sandbox", "--disable-gpu", "--dump-dom", url],
                       capture_output=True, timeout=300, check=True)
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--source", default="out/demo_inspection")
    args = ap.parse_args()
    src = Path(args.source)
    if not (src / "manifest.jsonl").is_file():
        raise SystemExit(f"{src} is not an inspection folder: run `make demo` first")
    rows = [json.loads(line) for line in (src / "manifest.jsonl").read_text().splitlines() if line.strip()]
    with tempfile.TemporaryDirectory() as tmp:
        big = Path(tmp) / "run"
        shutil.copytree(src / "results", big / "results")
        if (src / "run.json").is_file():
            shutil.copy(src / "run.json", big / "run.json")
        lines = [json.dumps({**rows[k % len(rows)], "image": f"pier{k // 100:02d}/frame{k:05d}.jpg"})
                 for k in range(args.frames)]
        (big / "manifest.jsonl").write_text("\n".join(lines) + "\n")
        info = write_report(big, progress=False)
        thumbs = sum(p.stat().st_size for p in (big / "report_files" / "thumbs").iterdir())
        rep = {"frames": info.frames, "synthetic": "one inspection's results repeated", "errors": info.errors,
               "html_bytes": info.html_bytes, "thumbnail_bytes": thumbs, "write_s": round(info.seconds, 2)}
        chromium = shutil.which("chromium")
        if chromium:
            blank = Path(tmp) / "blank.html"
            blank.write_text("<!DOCTYPE html><title>blank</title>")
            rep["open_s"] = round(_open_s(chromium, info.path.as_uri()), 2)
            rep["open_blank_s"] = round(_open_s(chromium, blank.as_uri()), 2)
        print(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
