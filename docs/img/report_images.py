"""Screenshots of an inspection report -> docs/img/report_demo.png, report.png, report_table.png.

Run from the repository root after ``make demo`` (``make docs-images`` does both):
``python docs/img/report_images.py --inspection out/demo_inspection --out docs/img``. Needs headless
Chromium (Debian: ``apt install chromium``). The test suite opens the same page kind in the browser
but writes its screenshots to a temporary folder; only this script writes the tracked pictures.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

from crackess.inspect.report import write_report


def shoot(browser: str, url: str, out: Path, size: str) -> None:
    # no background networking: on a closed network its connection attempts only slow the start
    subprocess.run([browser, "--headless=new", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    "--no-first-run", "--virtual-time-budget=5000", f"--screenshot={out}", f"--window-size={size}",
                    url], check=True, capture_output=True, timeout=120)
    print(f"wrote {out}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inspection", default="out/demo_inspection", help="a finished `crackess inspect` folder")
    ap.add_argument("--out", default="docs/img")
    args = ap.parse_args(argv)
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        print("headless Chromium is not installed (Debian: apt install chromium)", file=sys.stderr)
        return 1
    page = write_report(Path(args.inspection), progress=False).path.resolve().as_uri()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    shoot(browser, page + "#frame=0", out / "report_demo.png", "1400,900")
    shoot(browser, page + "#sort=max_width:desc&frame=0", out / "report.png", "1400,900")
    shoot(browser, page + "#sort=max_width:desc", out / "report_table.png", "1400,1000")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
