"""Writing pipeline results to disk, and resumable batch inspection.

Every file is written atomically (temporary file, fsync, rename), so a
crash or ``kill -9`` leaves either the previous state or the complete new
file. The inspection manifest is JSON Lines, one line per image, appended
only after that image's files are in place; on resume, a torn last line is
dropped and images already listed are skipped.
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
from tqdm import tqdm

from .._files import atomic_write_bytes, to_json
from ..data.io import read_image, write_png_atomic
from ..errors import CrackessError, DataError, OutputError
from ..pipeline.result import CrackResult

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


@dataclass
class WrittenFiles:
    mask: Path
    overlay: Path
    json: Path


def write_result(result: CrackResult, image: np.ndarray, out_dir: str | os.PathLike, stem: str) -> WrittenFiles:
    """``<stem>_mask.png`` (0/255), ``<stem>_overlay.png`` and ``<stem>.json`` in ``out_dir``."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create output folder {out}: {exc.strerror or exc}") from None
    files = WrittenFiles(out / f"{stem}_mask.png", out / f"{stem}_overlay.png", out / f"{stem}.json")
    try:
        write_png_atomic(files.mask, result.mask)
        write_png_atomic(files.overlay, result.overlay(image))
        atomic_write_bytes(files.json, result.to_json().encode())
    except OSError as exc:
        raise OutputError(f"cannot write results for {stem} in {out}: {exc.strerror or exc}") from None
    return files


def list_images(folder: str | os.PathLike, exclude: str | os.PathLike | None = None) -> list[Path]:
    """Image files under ``folder`` (recursive), in a stable sorted order.

    Files under ``exclude`` (the output folder, when it lies inside ``folder``)
    are left out, so a rerun never inspects its own results.
    """
    root = Path(folder)
    if not root.is_dir():
        raise DataError(f"input folder not found or not a folder: {root}")
    skip = Path(exclude).resolve() if exclude is not None else None
    found = []
    for p in root.rglob("*"):
        if not (p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()):
            continue
        if skip is not None and skip in p.resolve().parents:
            continue
        found.append(p)
    return sorted(found)


def _key(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix()


def _stem_for(key: str) -> str:
    """The output name of an image key (its path relative to the input folder): the whole key,
    extension included, with ``%`` and ``/`` percent-encoded. The map is one-to-one, so
    ``a.jpg`` and ``a.png``, or ``sub/x.png`` and ``sub__x.png``, can never share results, and
    the key can be read back from the name (``urllib.parse.unquote``)."""
    return key.replace("%", "%25").replace("/", "%2F")


def read_manifest(path: Path) -> dict[str, dict]:
    """Entries by image key; lines that do not parse (a torn final line) are ignored."""
    entries: dict[str, dict] = {}
    if not path.exists():
        return entries
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict) and "image" in row:
            entries[row["image"]] = row
    return entries


def _rewrite_manifest(path: Path, entries: Iterable[dict]) -> None:
    try:
        atomic_write_bytes(path, "".join(to_json(e) + "\n" for e in entries).encode())
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None


def _writable_out(out_dir: str | os.PathLike) -> Path:
    """Create ``out_dir`` and prove it writable now, so a run fails before its work, not after.

    The probe file has a unique name, so processes sharing one output folder
    (ranks of a split run) cannot remove each other's probe.
    """
    if not isinstance(out_dir, (str, os.PathLike)):
        raise OutputError(f"output folder must be a str or os.PathLike, got {type(out_dir).__name__}")
    p = Path(out_dir)
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test.", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"cannot write to output folder {p}: {exc.strerror or exc}") from None
    return p


def _remove_stale_temps(folder: Path, names: set[str]) -> int:
    """Delete temporary files a killed run left behind for the files in ``names``.

    ``atomic_write_bytes`` writes ``.<name>.<random>.tmp`` next to ``<name>``;
    only temps of ``names`` (this run's own outputs) are touched, so a
    process working on other images in the same folder is never disturbed.
    """
    n = 0
    if not folder.is_dir():
        return 0
    for p in folder.iterdir():
        nm = p.name
        if not (nm.startswith(".") and nm.endswith(".tmp")):
            continue
        target = nm[1:-4].rsplit(".", 1)[0]
        if target in names:
            try:
                p.unlink()
                n += 1
            except FileNotFoundError:
                pass
    return n


def _append(path: Path, row: dict) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(to_json(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


def inspect_folder(pipe, folder: str | os.PathLike, out_dir: str | os.PathLike, *, mm_per_px: float | None = None,
                   keys: list[str] | None = None, manifest_name: str = "manifest.jsonl", progress: bool = True,
                   summarise: bool = True) -> dict:
    """Run ``pipe`` on every image of ``folder``; resumable.

    ``keys`` restricts the run to these image keys (paths relative to
    ``folder``), e.g. one rank's share. Returns counts of this call.
    """
    root = Path(folder)
    _check_out_outside(root, Path(out_dir))
    images = list_images(root, exclude=out_dir)
    out = _writable_out(out_dir)
    lock = _lock_output(out, manifest_name)
    try:
        return _inspect(pipe, root, images, out, mm_per_px, keys, manifest_name, progress, summarise)
    finally:
        if lock is not None:
            lock.close()            # closing the file releases the lock


def _inspect(pipe, root: Path, images: list[Path], out: Path, mm_per_px, keys, manifest_name: str, progress: bool,
             summarise: bool) -> dict:
    todo_keys = [_key(p, root) for p in images]
    if keys is not None:
        wanted = set(keys)
        todo_keys = [k for k in todo_keys if k in wanted]
    manifest = out / manifest_name
    done = read_manifest(manifest)
    # Compact once: drops a torn line and duplicates from earlier crashes.
    _rewrite_manifest(manifest, done.values())
    todo = [k for k in todo_keys if k not in done]
    # A kill -9 inside an atomic write leaves its temporary file; clear ours.
    _remove_stale_temps(out, {manifest_name})
    _remove_stale_temps(out / "results", {f"{_stem_for(k)}{end}" for k in todo
                                          for end in ("_mask.png", "_overlay.png", ".json")})
    counts = {"total": len(todo_keys), "skipped": len(todo_keys) - len(todo), "ok": 0, "error": 0}
    for key in tqdm(todo, desc="inspect", disable=not progress, dynamic_ncols=True):
        t0 = time.perf_counter()
        row = {"image": key}
        try:
            img = read_image(root / key)
            res = pipe(img, mm_per_px=mm_per_px)
            files = write_result(res, img, out / "results", _stem_for(key))
            row.update(status="ok", cracks=res.num_cracks, crack_pixels=int(res.mask.sum()),
                       total_length_px=round(float(sum(c.length_px for c in res.cracks)), 2),
                       max_width_px=round(float(max((c.max_width_px for c in res.cracks), default=0.0)), 2),
                       mask=files.mask.relative_to(out).as_posix(), json=files.json.relative_to(out).as_posix())
            counts["ok"] += 1
        except OutputError:
            raise  # a full or read-only disk stops the run: nothing later could be written either
        except CrackessError as exc:
            row.update(status="error", error=f"{type(exc).__name__}: {exc}")
            counts["error"] += 1
        except Exception as exc:  # noqa: BLE001 - one frame hitting a bug must not end a long batch run
            row.update(status="error", error=f"internal error {type(exc).__name__}: {str(exc)[:300]}")
            counts["error"] += 1
        row["seconds"] = round(time.perf_counter() - t0, 3)
        try:
            _append(manifest, row)
        except OSError as exc:
            raise OutputError(f"cannot append to {manifest}: {exc.strerror or exc}") from None
    if summarise:
        write_summary(out, read_manifest(manifest).values())
    return counts


def _check_out_outside(root: Path, out: Path) -> None:
    """The output folder may sit inside the input folder (its files are then skipped), but it must
    not be the input folder or hold it: the run would then skip every image as its own output."""
    r, o = root.resolve(), out.resolve()
    if o == r or o in r.parents:
        raise OutputError(f"the output folder {out} is the input folder or contains it; write to a folder "
                          f"outside {root}, or to a new subfolder of it")


def _lock_output(out: Path, manifest_name: str):
    """An exclusive lock on this manifest for the whole run: a second run into the same folder stops
    at once instead of doing the same work and writing duplicate lines. torchrun ranks each write
    their own manifest part, so each takes its own lock. Released when the process ends."""
    try:
        import fcntl  # POSIX only: elsewhere (Windows) runs go unlocked
    except ImportError:  # pragma: no cover - the project runs on Linux
        return None
    path = out / f".{manifest_name}.lock"
    try:
        f = open(path, "a+")
    except OSError as exc:
        raise OutputError(f"cannot create the lock file {path}: {exc.strerror or exc}") from None
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise OutputError(f"another crackess run is writing {manifest_name} in {out}; wait for it to finish "
                          "or choose another --out") from None
    return f


def write_summary(out: Path, rows: Iterable[dict]) -> None:
    """``summary.csv`` and ``summary.png`` (crack counts and sizes) from manifest rows."""
    out = Path(out)
    rows = sorted(rows, key=lambda r: r["image"])
    cols = ["image", "status", "cracks", "crack_pixels", "total_length_px", "max_width_px", "error"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    try:
        atomic_write_bytes(out / "summary.csv", buf.getvalue().encode())
    except OSError as exc:
        raise OutputError(f"cannot write {out / 'summary.csv'}: {exc.strerror or exc}") from None
    write_png_atomic(out / "summary.png", _summary_plot(rows))


def _summary_plot(rows: list[dict]) -> np.ndarray:
    """Histograms of cracks per image and of total crack length, drawn with OpenCV (no matplotlib needed)."""
    ok = [r for r in rows if r.get("status") == "ok"]
    img = np.full((360, 900, 3), 255, np.uint8)
    cv2.putText(img, f"{len(ok)} images inspected, {len(rows) - len(ok)} failed", (20, 30),
                cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 2)
    panels = [("cracks per image", [r.get("cracks", 0) for r in ok], 20),
              ("total crack length (px)", [r.get("total_length_px", 0.0) for r in ok], 470)]
    for title, vals, x0 in panels:
        cv2.putText(img, title, (x0, 70), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1)
        if not vals:
            continue
        hist, edges = np.histogram(np.asarray(vals, float), bins=10)
        top = max(int(hist.max()), 1)
        for i, c in enumerate(hist):
            bh = int(240 * c / top)
            cv2.rectangle(img, (x0 + i * 40, 330 - bh), (x0 + i * 40 + 34, 330), (200, 60, 40), -1)
        cv2.putText(img, f"{edges[0]:.0f}", (x0, 352), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        cv2.putText(img, f"{edges[-1]:.0f}", (x0 + 360, 352), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        cv2.putText(img, f"max {top}", (x0 + 320, 90), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    return img


__all__ = ["write_result", "inspect_folder", "list_images", "read_manifest", "write_summary", "IMAGE_SUFFIXES"]
