"""``benchmarks/run.py NAME`` is the one entry point from a checkout: the same parser as ``crackess bench``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "run.py"


def test_run_script_reaches_each_benchmark_parser():
    out = subprocess.run([sys.executable, str(SCRIPT), "cmrm", "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "--quick" in out.stdout and "--json" in out.stdout


def test_run_script_refuses_an_unknown_benchmark():
    out = subprocess.run([sys.executable, str(SCRIPT), "nonsense"], capture_output=True, text=True, timeout=120)
    assert out.returncode != 0
    assert "Traceback" not in out.stderr and "nonsense" in out.stderr
