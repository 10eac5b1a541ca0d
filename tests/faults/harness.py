"""Fault-injection helpers shared by ``tests/faults`` (quick) and ``benchmarks/faults/run_faults.py`` (long).

Frames are small crops stitched from real crack photographs plus a share of
corrupt files; weights are tiny random models saved as real checkpoint files,
so ``crackess inspect`` runs end to end as a subprocess that can be killed.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


def make_weights(folder: Path) -> dict[str, Path]:
    import torch

    from crackess.detect import YOLOv8
    from crackess.segment import EdgeSAM
    from crackess.checkpoints import atomic_save, make_checkpoint

    folder.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    seg, det = folder / "seg.pt", folder / "det.pt"
    EdgeSAM(img_size=64).save(seg)
    atomic_save(make_checkpoint("yolov8", YOLOv8(scale="n", nc=1).state_dict(), {"imgsz": 64}), det)
    return {"segmenter": seg, "detector": det}


def make_frames(data_dir: Path, folder: Path, n_good: int = 12, n_bad: int = 3, seed: int = 0,
                size: int = 48) -> dict[str, list[str]]:
    """``n_good`` frames (two ``size`` px crops side by side, PNG and JPEG, some in a sub-folder) and
    ``n_bad`` corrupt ones (truncated JPEG, text named .jpg, zero-byte PNG, ...). Returns the keys."""
    from PIL import Image

    from crackess.data.io import read_image

    rng = np.random.default_rng(seed)
    srcs = sorted((data_dir / "uav_crack_kaggle" / "images").glob("*.jpg"))[:4]
    pics = [read_image(p) for p in srcs]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sub").mkdir(exist_ok=True)
    good, bad = [], []
    for i in range(n_good):
        crops = []
        for _ in range(2):
            im = pics[int(rng.integers(len(pics)))]
            y, x = int(rng.integers(0, im.shape[0] - size)), int(rng.integers(0, im.shape[1] - size))
            crops.append(im[y:y + size, x:x + size])
        frame = np.concatenate(crops, axis=1)
        key = f"{'sub/' if i % 4 == 3 else ''}frame{i:04d}.{'png' if i % 2 else 'jpg'}"
        Image.fromarray(frame).save(folder / key, quality=95)
        good.append(key)
    for j in range(n_bad):
        kind = j % 4
        key = f"bad{j:04d}.{'png' if kind == 2 else 'jpg'}"
        p = folder / key
        if kind == 0:
            data = (folder / good[0]).read_bytes() if good[0].endswith(".jpg") else b"\xff\xd8\xff"
            p.write_bytes(data[: len(data) // 3])
        elif kind == 1:
            p.write_text("not an image\n")
        elif kind == 2:
            p.write_bytes(b"")
        else:
            p.write_bytes(rng.integers(0, 256, 700, dtype=np.uint8).tobytes())
        bad.append(key)
    return {"good": sorted(good), "bad": sorted(bad)}


def inspect_argv(frames: Path, out: Path, weights: dict[str, Path], *extra: str) -> list[str]:
    return [sys.executable, "-m", "crackess", "inspect", str(frames), "--out", str(out),
            "--segmenter", str(weights["segmenter"]), "--detector", str(weights["detector"]),
            "--points", "2", "--max-boxes", "2", "--no-progress", *extra]


def child_env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONPATH=str(REPO))
    return env


def manifest_lines(out: Path, name: str = "manifest.jsonl") -> int:
    p = out / name
    return len(p.read_bytes().splitlines()) if p.exists() else 0


def run_with_kills(argv: list[str], out: Path, kills: int, rng: np.random.Generator, max_wait: float = 120.0,
                   manifest: str = "manifest.jsonl") -> dict:
    """Start ``argv`` ``kills`` times, each time kill -9 it at a random moment once it is working.

    A kill lands after the manifest has grown (so work is under way) plus a
    random delay of up to ~2 images. Returns how many kills landed and how
    many runs finished before their kill.
    """
    landed = finished_early = 0
    for _ in range(kills):
        before = manifest_lines(out, manifest)
        proc = subprocess.Popen(argv, env=child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        t0 = time.monotonic()
        # wait for the first new manifest line (or a random share of start-up time)
        while proc.poll() is None and manifest_lines(out, manifest) <= before and time.monotonic() - t0 < max_wait:
            time.sleep(0.02)
        time.sleep(float(rng.uniform(0.0, 0.6)))
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            landed += 1
        else:
            finished_early += 1
            proc.wait()
    return {"kills": landed, "finished_before_kill": finished_early}


def run_to_end(argv: list[str], timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run(argv, env=child_env(), capture_output=True, text=True, timeout=timeout)


def verify(frames: Path, out: Path, keys: dict[str, list[str]], manifest: str = "manifest.jsonl") -> dict:
    """Every frame listed exactly once, outputs present and valid, manifest and files agree.

    Returns counts; ``problems`` lists what is wrong (empty when all holds).
    """
    from crackess.data.io import read_image, read_mask
    from crackess.inspect.folder import _stem_for

    problems: list[str] = []
    rows: dict[str, dict] = {}
    lines = (out / manifest).read_text().splitlines() if (out / manifest).exists() else []
    for ln in lines:
        try:
            row = json.loads(ln)
        except ValueError:
            problems.append(f"manifest line does not parse: {ln[:80]!r}")
            continue
        if row["image"] in rows:
            problems.append(f"{row['image']} listed twice")
        rows[row["image"]] = row
    expected_files = set()
    lost = corrupt = 0
    for k in keys["good"]:
        row = rows.get(k)
        if row is None or row.get("status") != "ok":
            lost += 1
            problems.append(f"{k}: not done ({row})")
            continue
        stem = _stem_for(k)
        for f in (f"{stem}_mask.png", f"{stem}_overlay.png", f"{stem}.json"):
            expected_files.add(f)
        try:
            m = read_mask(out / row["mask"])
            h, w = read_image(frames / k).shape[:2]
            meta = json.loads((out / row["json"]).read_text())
            ov = read_image(out / "results" / f"{stem}_overlay.png")
            if m.shape != (h, w) or ov.shape[:2] != (h, w) or meta["image_size"] != [h, w]:
                raise ValueError(f"sizes {m.shape} {ov.shape} {meta['image_size']} vs {(h, w)}")
            if int(m.sum()) != row["crack_pixels"]:
                raise ValueError(f"mask has {int(m.sum())} crack pixels, manifest says {row['crack_pixels']}")
        except Exception as exc:  # noqa: BLE001
            corrupt += 1
            problems.append(f"{k}: output invalid: {type(exc).__name__}: {exc}")
    for k in keys["bad"]:
        row = rows.get(k)
        if row is None or row.get("status") != "error" or len(row.get("error", "")) < 12:
            problems.append(f"{k}: corrupt frame not listed with its error ({row})")
    extra_rows = set(rows) - set(keys["good"]) - set(keys["bad"])
    if extra_rows:
        problems.append(f"manifest lists unknown images {sorted(extra_rows)[:5]}")
    present = {p.name for p in (out / "results").iterdir()} if (out / "results").is_dir() else set()
    if present - expected_files:
        problems.append(f"files not in the manifest: {sorted(present - expected_files)[:5]}")
    return {"rows": len(rows), "lost": lost, "corrupt": corrupt, "problems": problems}


def masks(out: Path, keys: list[str]) -> dict[str, bytes]:
    """Raw mask bytes per key (PNG encoding is deterministic, so equal bytes = equal masks)."""
    from crackess.data.io import read_mask
    from crackess.inspect.folder import _stem_for

    return {k: np.packbits(read_mask(out / "results" / f"{_stem_for(k)}_mask.png")).tobytes() for k in keys}
