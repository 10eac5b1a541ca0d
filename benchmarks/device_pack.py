"""Pack what ``benchmarks/device_check.sh`` reads into one folder, for a CUDA machine without the data.

    python -m benchmarks.device_pack [--data-root DIR] [--out .device]

The GPU checks (``benchmarks/device_check.sh``) need a few real frames: the validation and test
images of ``uav_crack_kaggle`` (the CMRM-cost images, the stitched 2000 x 3500 frame, the tests'
crops) and the first survey frames of ``nha12d_dev``. This copies exactly those (about 8 MB),
with split files that list only what was copied, into ``OUT/shared/data`` in the layout the
datasets and the tests read (``CRACKESS_DATA``, ``CRACKESS_SHARED``). ``OUT`` is git-ignored
scratch: copy the checkout with it to the GPU machine, then delete it (``make device-clean``);
never commit or publish it. Each set's ``SOURCE.txt`` (origin and terms) travels with it.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from crackess.data.datasets import default_data_roots
from crackess.errors import DataError

#: ``{set: {split: how many of its first stems (None: all)}}``: what the device checks read.
WANTED: dict[str, dict[str, int | None]] = {
    "uav_crack_kaggle": {"val": None, "test": None},
    # the survey rows time the first three validation frames; the graph rows the first one
    "nha12d_dev": {"val": 3},
}
#: files of a set's folder copied whole when present (small: provenance, terms, per-image metadata)
SET_FILES = ("SOURCE.txt", "LICENSE.txt", "metadata.csv")


def _find_set(name: str, roots: list[Path]) -> Path:
    for r in roots:
        if (r / name / "images").is_dir():
            return r / name
    raise DataError(f"set {name!r} not found under {', '.join(map(str, roots))} (pass --data-root)")


def _stem_files(folder: Path, stem: str) -> list[Path]:
    found = sorted(p for p in folder.glob(f"{stem}.*") if p.is_file())
    if not found:
        raise DataError(f"{folder} has no file for {stem!r}")
    return found


def pack(out: str | Path, data_root: str | Path | None = None) -> dict[str, int]:
    """Copy :data:`WANTED` into ``out/shared/data``; ``{set: images copied}``. An existing ``out``
    is replaced only if it holds a previous pack (its ``shared/data``), so a wrong path never
    deletes anything else."""
    roots = [Path(data_root)] if data_root is not None else default_data_roots()
    out = Path(out)
    dest = out / "shared" / "data"
    if out.exists():
        if not dest.is_dir() or any(p.name != "shared" for p in out.iterdir()):
            raise DataError(f"{out} exists and is not a device pack: choose another --out or remove it")
        shutil.rmtree(out)
    counts: dict[str, int] = {}
    for name, splits in WANTED.items():
        src = _find_set(name, roots)
        to = dest / name
        (to / "splits").mkdir(parents=True)
        (to / "images").mkdir()
        (to / "masks").mkdir()
        for f in SET_FILES:
            if (src / f).is_file():
                shutil.copy2(src / f, to / f)
        copied: set[str] = set()
        for split, count in splits.items():
            split_file = src / "splits" / f"{split}.txt"
            if not split_file.is_file():
                raise DataError(f"{name} has no split {split!r} ({split_file} missing)")
            stems = split_file.read_text().split()
            stems = stems if count is None else stems[:count]
            (to / "splits" / f"{split}.txt").write_text("".join(s + "\n" for s in stems))
            for s in stems:
                if s in copied:
                    continue
                for kind in ("images", "masks"):
                    for f in _stem_files(src / kind, s):
                        shutil.copy2(f, to / kind / f.name)
                copied.add(s)
        counts[name] = len(copied)
    return counts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.device_pack", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", help="folder of crack sets (default: crackess.data default roots)")
    ap.add_argument("--out", default=".device", help="the pack folder (default .device, git-ignored)")
    args = ap.parse_args(argv)
    try:
        counts = pack(args.out, args.data_root)
    except DataError as exc:
        print(f"device_pack: error: {exc}", file=sys.stderr)
        return 1
    size = sum(p.stat().st_size for p in Path(args.out).rglob("*") if p.is_file())
    print(f"packed {', '.join(f'{k}: {v} images' for k, v in counts.items())} into {args.out} "
          f"({size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
