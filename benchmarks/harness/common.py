"""Shared pieces of the benchmarks: timing, machine metadata, real masks, JSON output."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import torch

from crackess._checks import check_device
from crackess._files import to_json
from crackess._version import __version__
from crackess.checkpoints import atomic_write_bytes
from crackess.data.datasets import default_data_roots
from crackess.data.io import read_mask
from crackess.errors import DataError, InputError
from crackess.runtime import allocator_state

# ----------------------------------------------------------------------------- arguments


def parse_device(text: str) -> torch.device:
    """``cpu``, ``cuda`` or ``cuda:N``; an unavailable CUDA device is refused before any work starts."""
    return check_device(text, "--device")


def check_positive(name: str, value: int, low: int = 1, high: int | None = None) -> int:
    """Integer CLI values in ``[low, high]``, with the option name in the error."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
        raise InputError(f"{name} must be an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        rng = f"{low}..{high}" if high is not None else f">= {low}"
        raise InputError(f"{name} must be {rng}, got {value}")
    return int(value)


# ----------------------------------------------------------------------------- timing
def synchronize(device: torch.device) -> None:
    """Wait for queued device work, so the clock measures the work and not its launch."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@dataclass
class Timing:
    """Wall-clock seconds of ``repeats`` calls after ``warmup`` untimed ones."""

    samples: list[float]
    warmup: int

    def to_dict(self) -> dict:
        s = np.asarray(self.samples, dtype=np.float64)
        q1, med, q3 = (float(v) for v in np.percentile(s, [25, 50, 75]))
        return {"median_s": med, "q1_s": q1, "q3_s": q3, "iqr_s": q3 - q1, "min_s": float(s.min()),
                "max_s": float(s.max()), "repeats": len(self.samples), "warmup": self.warmup,
                "samples_s": [float(v) for v in s]}

    @property
    def median(self) -> float:
        return float(np.median(self.samples))


def time_call(fn: Callable[[], object], device: torch.device, repeats: int, warmup: int = 1) -> Timing:
    """Time ``fn()`` ``repeats`` times after ``warmup`` calls.

    Warm-up calls pay for lazy initialisation (allocator growth, kernel
    selection, CUDA context) that a steady-state pipeline does not; the
    device is synchronised before the clock starts and before it stops.
    """
    for _ in range(warmup):
        fn()
    synchronize(device)
    samples = []
    for _ in range(repeats):
        synchronize(device)
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        samples.append(time.perf_counter() - t0)
    return Timing(samples, warmup)


def time_alternating(fns: dict[str, Callable[[], object]], device: torch.device, rounds: int,
                     warmup: int = 1) -> dict[str, Timing]:
    """Time several callables in turn: every one ``warmup`` times, then one call of each per round.

    On a shared machine a slow spell then hits every callable about equally, where timing one
    after the other would charge it to whichever ran during it. Compare the medians, or the
    minima when the spells are long (each :class:`Timing` keeps every sample).
    """
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    samples: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            synchronize(device)
            t0 = time.perf_counter()
            fn()
            synchronize(device)
            samples[k].append(time.perf_counter() - t0)
    return {k: Timing(v, warmup) for k, v in samples.items()}


class StealMeter:
    """The share of CPU time the hypervisor took from this machine since the meter was made, read
    by :meth:`fraction` (the ``steal`` column of Linux's ``/proc/stat``; ``None`` where that file
    is missing).

    A virtual machine whose cores are shared with other guests runs every call slower, and
    unevenly: ratios measured side by side stay meaningful, absolute times do not.
    """

    def __init__(self) -> None:
        self._t0 = self._read()

    @staticmethod
    def _read() -> tuple[int, int] | None:
        try:
            with open("/proc/stat") as f:
                fields = f.readline().split()
        except OSError:
            return None
        if not fields or fields[0] != "cpu" or len(fields) < 9:
            return None
        ticks = [int(v) for v in fields[1:]]
        return ticks[7], sum(ticks[:8])       # steal, and user..steal (guest time is inside user)

    def fraction(self) -> float | None:
        t1 = self._read()
        if self._t0 is None or t1 is None or t1[1] <= self._t0[1]:
            return None
        return (t1[0] - self._t0[0]) / (t1[1] - self._t0[1])


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two boolean masks of one frame; 1.0 when both are empty (they agree)."""
    union = int((a | b).sum())
    return 1.0 if union == 0 else float((a & b).sum() / union)


def fmt_ms(t: dict) -> str:
    """``median ± IQR/2`` in milliseconds, as the tables print it."""
    return f"{t['median_s'] * 1e3:9.2f} ± {t['iqr_s'] * 500:7.2f}"


# ----------------------------------------------------------------------------- metadata
def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# The CPU features the timings depend on most: two "AMD EPYC" hosts of this project differed in
# AVX-512 and bf16, and so in every ratio that involves oneDNN or bf16.
_VECTOR_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def _cpu_vector_isa() -> list[str] | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                return [f for f in _VECTOR_FLAGS if f in flags]
    except OSError:
        pass
    return None


def _git(*args: str) -> subprocess.CompletedProcess | None:
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None
    try:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None


def _git_commit() -> str | None:
    out = _git("rev-parse", "--short", "HEAD")
    return (out.stdout.strip() or None) if out is not None else None


def code_modified(*paths: str) -> bool | None:
    """Whether tracked files under ``paths`` (relative to the checkout) differ from the commit, so
    numbers measured now are not reproducible from the commit alone; ``None`` outside a git checkout."""
    out = _git("status", "--porcelain", "--untracked-files=no", "--", *paths)
    return bool(out.stdout.strip()) if out is not None and out.returncode == 0 else None


def describe_machine(device: torch.device) -> dict:
    """What a reader needs to compare numbers across runs: hardware, load, versions, threads, date."""
    meta = {
        "date_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "cpu_model": _cpu_model(),
        "cpu_vector_isa": _cpu_vector_isa(),
        "cpu_cores_logical": os.cpu_count(),
        "cpu_cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "load_average_1_5_15": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "crackess": __version__,
        "git_commit": _git_commit(),
        # the package and the harness: a change anywhere in them can move a figure
        "code_modified_since_commit": code_modified("crackess", "benchmarks/harness"),
        "refine_code_modified_since_commit": code_modified("crackess/refine"),
        "torch_num_threads": torch.get_num_threads(),
        "torch_num_interop_threads": torch.get_num_interop_threads(),
        "opencv_num_threads": cv2.getNumThreads(),
        "device": str(device),
        # the crackess command tunes glibc's malloc thresholds (crackess.runtime); code that calls
        # the harness itself does not, and page faults then cost 5-12 % of an fp32 frame
        "allocator": allocator_state(),
    }
    try:
        import kornia  # optional: kornia is the [bench] extra

        meta["kornia"] = kornia.__version__
    except ImportError:  # installed without the [bench] extra
        meta["kornia"] = None
    if device.type == "cuda":
        meta["cuda_device"] = torch.cuda.get_device_name(device)
        meta["cuda_runtime"] = torch.version.cuda
    return meta


# Source for ``python -c`` probes: ``peak_mib()``, the peak resident set of the probe's own process
# (VmHWM). ru_maxrss survives exec on Linux, so a probe started from the large bench process would
# report the bench's peak whenever its own is lower; ru_maxrss is the fallback off Linux.
PEAK_SOURCE = r"""
import resource
def peak_mib():
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
"""


def child_env(**extra: str) -> dict[str, str]:
    """This process's environment for a probe run with ``python -c``: the checkout that holds
    ``crackess`` and ``benchmarks`` first on ``PYTHONPATH`` (the child imports this harness from
    it, wherever it is started), plus ``extra`` variables."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(extra)
    return env


def set_threads(threads: int) -> None:
    """Same thread count for torch and OpenCV, so neither side of a comparison gets more cores."""
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


# ----------------------------------------------------------------------------- data
def _mask_sets(data_root: str | os.PathLike | None) -> list[tuple[str, list[Path]]]:
    """``(set name, sorted mask files)`` for every set under the root(s); a root may itself be a set."""
    roots = [Path(data_root)] if data_root is not None else default_data_roots()
    if data_root is not None and not Path(data_root).is_dir():
        raise DataError(f"--data-root {data_root} is not a folder")
    sets: list[tuple[str, list[Path]]] = []
    for root in roots:
        if not root.is_dir():
            continue
        candidates = [root] if (root / "masks").is_dir() else sorted(p for p in root.iterdir() if p.is_dir())
        for d in candidates:
            if (d / "masks").is_dir():
                files = sorted(p for p in (d / "masks").iterdir() if p.suffix.lower() == ".png"
                               and not p.name.startswith("."))
                if files:
                    sets.append((d.name, files))
    if not sets:
        where = data_root if data_root is not None else os.pathsep.join(str(r) for r in roots)
        raise DataError(f"no <set>/masks/*.png found under {where}; pass --data-root or set CRACKESS_DATA")
    return sets


@dataclass
class MaskCrop:
    """One real ground-truth mask, resized to the benchmark size (``(S, S)`` bool)."""

    mask: np.ndarray
    source: str   # set name
    stem: str     # file stem (no folder, so reports carry no machine paths)


def load_crack_masks(count: int, size: int, seed: int = 0,
                     data_root: str | os.PathLike | None = None) -> list[MaskCrop]:
    """``count`` real crack masks at ``size x size``, picked with a fixed seed.

    Sets take turns (round-robin in name order), so every set is in the
    batch; within a set, files are drawn without replacement by
    ``numpy.random.default_rng(seed)``. Masks that are empty after resizing
    are skipped: CMRM only ever sees crops around a detected crack. Resizing
    is ``cv2.INTER_LINEAR`` on 0/255 and ``> 127``, as in the CMRM tests.
    When the sets hold fewer usable masks than ``count``, files are reused
    (the JSON reports ``unique_masks``).
    """
    sets = _mask_sets(data_root)
    rng = np.random.default_rng(seed)
    queues = [(name, [files[i] for i in rng.permutation(len(files))]) for name, files in sets]
    out: list[MaskCrop] = []
    used: list[list[Path]] = [[] for _ in queues]
    pos = [0] * len(queues)
    tries = 0
    while len(out) < count:
        s = tries % len(queues)
        tries += 1
        name, files = queues[s]
        if pos[s] < len(files):
            f = files[pos[s]]
            pos[s] += 1
            m = read_mask(f)
            r = cv2.resize(m.astype(np.uint8) * 255, (size, size), interpolation=cv2.INTER_LINEAR) > 127
            if r.any():
                out.append(MaskCrop(r, name, f.stem))
                used[s].append(f)
        elif all(p >= len(q[1]) for p, q in zip(pos, queues)):
            pool = [c for c in out]
            if not pool:
                raise DataError("every mask found is empty after resizing; nothing to benchmark")
            # Reuse in a seeded order; callers perturb each copy with its own seed.
            while len(out) < count:
                out.append(pool[int(rng.integers(len(pool)))])
            break
    return out


# ----------------------------------------------------------------------------- output
def check_json_path(path: str | os.PathLike | None) -> None:
    """Refuse an unusable ``--json`` before minutes of measuring, not after."""
    if path is None:
        return
    if not str(path).strip():
        raise InputError("--json needs a file name")
    p = Path(path)
    if p.is_dir():
        raise InputError(f"--json {path} is a folder; give a file name")
    if not p.parent.is_dir():
        raise InputError(f"--json {path}: folder {p.parent} does not exist")


def write_json(path: str | os.PathLike, report: dict) -> None:
    """Write the report atomically (a half-written JSON is worse than none)."""
    check_json_path(path)
    atomic_write_bytes(Path(path), (to_json(report, indent=1, nonfinite="null") + "\n").encode())


def format_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """Plain left-aligned text table."""
    cells = [[str(h) for h in header]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
