"""Writing pipeline results to disk, and resumable batch inspection.

Every file is written atomically (temporary file, fsync, rename), so a
crash or ``kill -9`` leaves either the previous state or the complete new
file. The inspection manifest is JSON Lines, one line per image, appended
only after that image's files are in place; on resume, a torn last line is
dropped.

A resume checks what it skips. An image counts as done only when its last
manifest line says ``ok``, its three result files exist, and its source file
has the size, modification time and content fingerprint (BLAKE2b of its size
and its first and last 64 KiB) recorded in that line. Anything else is
inspected again: images that failed, whose results were deleted, or whose
file was replaced. :func:`inspect_folder` returns how many were redone, and
why.

Image keys are paths relative to the input folder. A file name the file
system holds as bytes that are not UTF-8 (an old network share's Latin-1
``café.jpg``) gets its undecodable bytes written ``%XX`` and a literal ``%``
written ``%25``: one-to-one, valid text in every manifest, CSV, JSON and
report (:func:`image_key`, :func:`key_path`).

Inputs are only frames: a folder that holds a crackess run (a ``run.json`` or
a manifest) is not searched for images, wherever it lies in the input.
"""

from __future__ import annotations

import csv
import hashlib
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


#: The record of a run's settings, weights, scale and input folder.
RUN_FILE = "run.json"
#: Files that mark a folder as a crackess run's output (never searched for frames).
RUN_MARKERS = (RUN_FILE, "manifest.jsonl")


def is_run_folder(folder: Path) -> bool:
    """True when ``folder`` holds a crackess run: a ``run.json``, a manifest or a manifest part."""
    try:
        names = os.listdir(folder)
    except OSError:
        return False
    return any(n in RUN_MARKERS or (n.startswith("manifest.") and n.endswith(".jsonl")) for n in names)


def list_images(folder: str | os.PathLike, exclude: str | os.PathLike | None = None,
                skipped: list[Path] | None = None) -> list[Path]:
    """Image files under ``folder`` (recursive), in a stable sorted order.

    Files under ``exclude`` (the output folder, when it lies inside ``folder``) are left out,
    and so is every folder below ``folder`` that holds a crackess run (:func:`is_run_folder`),
    so a rerun never inspects its own results or an earlier run's. Those folders are appended
    to ``skipped`` when it is given.
    """
    root = Path(folder)
    if not root.is_dir():
        raise DataError(f"input folder not found or not a folder: {root}")
    skip = Path(exclude).resolve() if exclude is not None else None
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        keep = []
        for d in sorted(dirnames):
            sub = here / d
            if skip is not None and sub.resolve() == skip:
                continue
            if is_run_folder(sub):
                if skipped is not None:
                    skipped.append(sub)
                continue
            keep.append(d)
        dirnames[:] = keep
        for f in filenames:
            p = here / f
            if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file():
                found.append(p)
    return sorted(found)


def _escape(text: str, percent: bool) -> str:
    # os.fsdecode keeps an undecodable byte b as the lone surrogate U+DC00 + b
    out = []
    for ch in text:
        if percent and ch == "%":
            out.append("%25")
        elif "\udc80" <= ch <= "\udcff":
            out.append(f"%{ord(ch) - 0xDC00:02X}")
        elif "\ud800" <= ch <= "\udfff":
            out.append(f"%u{ord(ch):04X}")
        else:
            out.append(ch)
    return "".join(out)


def image_key(path: Path, root: Path) -> str:
    """The key of an image: its path relative to ``root`` as text, ``/``-separated, with bytes
    that are not UTF-8 written ``%XX`` and ``%`` written ``%25`` (one-to-one; module docstring)."""
    return _escape(path.relative_to(root).as_posix(), percent=True)


def printable(text: str) -> str:
    """``text`` with the bytes of undecodable file names written ``%XX``: always valid UTF-8, so a
    message that quotes such a name can go into any JSON, CSV or page."""
    return _escape(text, percent=False)


def key_path(key: str, root: Path) -> Path:
    """The file an :func:`image_key` names under ``root`` (its inverse)."""
    buf = bytearray()
    i = 0
    while i < len(key):
        if key[i] == "%" and _is_hex(key[i + 1:i + 3]):
            buf.append(int(key[i + 1:i + 3], 16))
            i += 3
        else:
            buf += key[i].encode("utf-8")
            i += 1
    return root / os.fsdecode(bytes(buf))


def _is_hex(s: str) -> bool:
    return len(s) == 2 and all(c in "0123456789abcdefABCDEF" for c in s)


def source_fingerprint(path: Path) -> dict:
    """``size``, ``mtime_ns`` and ``hash`` (BLAKE2b of the size and the first and last 64 KiB) of a
    source file: what a resume compares before it trusts an earlier result."""
    st = path.stat()
    h = hashlib.blake2b(digest_size=16)
    h.update(str(st.st_size).encode())
    with open(path, "rb") as f:
        h.update(f.read(65536))
        if st.st_size > 131072:
            f.seek(-65536, os.SEEK_END)
            h.update(f.read(65536))
    return {"size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns), "hash": h.hexdigest()}


def _redo_reason(row: dict | None, path: Path, out: Path) -> str | None:
    """Why an image must be inspected (again), or None when its earlier result stands."""
    if row is None:
        return "new"
    if row.get("status") != "ok":
        return "failed before"
    for rel in (row.get("mask"), row.get("json"), row.get("overlay")):
        if not isinstance(rel, str) or not (out / rel).is_file():
            return "result files missing"
    src = row.get("source")
    if not isinstance(src, dict):
        return "no source fingerprint"
    try:
        st = path.stat()
        if st.st_size != src.get("size") or st.st_mtime_ns != src.get("mtime_ns"):
            return "source changed"
        if source_fingerprint(path).get("hash") != src.get("hash"):
            return "source changed"
    except OSError:
        return "source unreadable"
    return None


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
    skipped_runs: list[Path] = []
    images = list_images(root, exclude=out_dir, skipped=skipped_runs)
    out = _writable_out(out_dir)
    lock = _lock_output(out, manifest_name)
    try:
        counts = _inspect(pipe, root, images, out, mm_per_px, keys, manifest_name, progress, summarise)
    finally:
        if lock is not None:
            lock.close()            # closing the file releases the lock
    counts["skipped_run_folders"] = [p.relative_to(root).as_posix() for p in skipped_runs]
    return counts


def _inspect(pipe, root: Path, images: list[Path], out: Path, mm_per_px, keys, manifest_name: str, progress: bool,
             summarise: bool) -> dict:
    by_key = {image_key(p, root): p for p in images}
    todo_keys = list(by_key)
    if keys is not None:
        wanted = set(keys)
        todo_keys = [k for k in todo_keys if k in wanted]
    manifest = out / manifest_name
    done = read_manifest(manifest)
    scales = {r["mm_per_px"] for r in done.values() if r.get("status") == "ok" and "mm_per_px" in r}
    if scales - {mm_per_px}:
        raise OutputError(f"{out} holds results made with mm_per_px={sorted(scales, key=str)}, and this run uses "
                          f"{mm_per_px}: one run has one unit. Use another output folder, or start the results "
                          "over (crackess inspect --new-settings)")
    # Compact once: drops a torn line and duplicates from earlier crashes.
    _rewrite_manifest(manifest, done.values())
    reasons = {k: _redo_reason(done.get(k), by_key[k], out) for k in todo_keys}
    todo = [k for k in todo_keys if reasons[k] is not None]
    redone: dict[str, int] = {}
    for k in todo:
        why = reasons[k]
        if why != "new" and why is not None:
            redone[why] = redone.get(why, 0) + 1
    # A kill -9 inside an atomic write leaves its temporary file; clear ours.
    _remove_stale_temps(out, {manifest_name})
    _remove_stale_temps(out / "results", {f"{_stem_for(k)}{end}" for k in todo
                                          for end in ("_mask.png", "_overlay.png", ".json")})
    counts: dict = {"total": len(todo_keys), "skipped": len(todo_keys) - len(todo), "ok": 0, "error": 0,
                    "redone": redone}
    for key in tqdm(todo, desc="inspect", disable=not progress, dynamic_ncols=True):
        t0 = time.perf_counter()
        row: dict = {"image": key}
        path = by_key[key]
        try:
            source = source_fingerprint(path)
            img = read_image(path)
            res = pipe(img, mm_per_px=mm_per_px)
            files = write_result(res, img, out / "results", _stem_for(key))
            row.update(status="ok", cracks=res.num_cracks, crack_pixels=int(res.mask.sum()),
                       total_length_px=round(float(sum(c.length_px for c in res.cracks)), 2),
                       max_width_px=round(float(max((c.max_width_px for c in res.cracks), default=0.0)), 2),
                       mask=files.mask.relative_to(out).as_posix(), json=files.json.relative_to(out).as_posix(),
                       overlay=files.overlay.relative_to(out).as_posix(), source=source,
                       mm_per_px=mm_per_px)
            counts["ok"] += 1
        except OutputError:
            raise  # a full or read-only disk stops the run: nothing later could be written either
        except CrackessError as exc:
            row.update(status="error", error=printable(f"{type(exc).__name__}: {exc}"))
            counts["error"] += 1
        except OSError as exc:
            # the source vanished or is still being copied: a later resume retries it
            row.update(status="error", error=printable(f"cannot read {key}: {exc.strerror or exc}"))
            counts["error"] += 1
        except Exception as exc:  # noqa: BLE001 - one frame hitting a bug must not end a long batch run
            row.update(status="error", error=printable(f"internal error {type(exc).__name__}: {str(exc)[:300]}"))
            counts["error"] += 1
        row["seconds"] = round(time.perf_counter() - t0, 3)
        try:
            _append(manifest, row)
        except OSError as exc:
            raise OutputError(f"cannot append to {manifest}: {exc.strerror or exc}") from None
    redid = any(done.get(k) is not None for k in todo)
    if redid or summarise:
        final = read_manifest(manifest)
        if redid:
            # a redone image has a newer line: keep one line per image
            _rewrite_manifest(manifest, final.values())
        if summarise:
            write_summary(out, final.values())
    return counts


#: Settings that change how a run computes, not what it finds: they may differ between a run and its resume.
VOLATILE_SETTINGS = frozenset({"device", "paste_chunk", "cmrm_engine", "initial_mask"})
_RESULT_ENTRIES = ("results", "summary.csv", "summary.png", "report.html", "report_files")


def run_differences(old: dict, new: dict) -> list[str]:
    """What differs between two ``run.json`` records (settings, weights, scale, input folder),
    leaving out :data:`VOLATILE_SETTINGS`; one readable line each."""
    diffs = []
    for field in ("folder", "mm_per_px"):
        if old.get(field) != new.get(field):
            diffs.append(f"{field}: {old.get(field)!r} -> {new.get(field)!r}")
    for group in ("settings", "weights"):
        a, b = old.get(group) or {}, new.get(group) or {}
        for k in sorted(set(a) | set(b)):
            if group == "settings" and k in VOLATILE_SETTINGS:
                continue
            if a.get(k) != b.get(k):
                diffs.append(f"{group}.{k}: {a.get(k)!r} -> {b.get(k)!r}")
    return diffs


def start_run(out: Path, run: dict, new_settings: bool = False) -> str | None:
    """Make ``out`` a folder of one run with the settings ``run`` (a ``run.json`` record) before
    anything is inspected, and write ``run.json``.

    An ``out`` holding results of other settings (or results and no ``run.json`` to say how they
    were made) is refused with :class:`OutputError` naming the differences, unless
    ``new_settings``: then the earlier results move to ``out/superseded-<UTC time>/`` and the run
    starts over. Returns that folder's name when results moved, else None.
    """
    out = Path(out)
    run_file = out / RUN_FILE
    # an empty manifest part or results folder is another rank of this run starting up
    has_results = any(m.stat().st_size > 0 for m in out.glob("manifest*.jsonl")) or \
        ((out / "results").is_dir() and any((out / "results").iterdir()))
    old: dict | None = None
    if run_file.is_file():
        try:
            loaded = json.loads(run_file.read_text(encoding="utf-8"))
            old = loaded if isinstance(loaded, dict) else {}
        except ValueError:
            old = {}
    diffs = run_differences(old, run) if old is not None else (["no run.json says how they were made"]
                                                                 if has_results else [])
    moved = None
    if diffs:
        if not new_settings:
            raise OutputError(f"{out} holds results of another run: " + "; ".join(diffs[:8])
                              + (f" (+{len(diffs) - 8} more)" if len(diffs) > 8 else "")
                              + ". Use another --out, or pass --new-settings to start the results over "
                              "(the earlier ones move to a superseded-<time> subfolder)")
        moved = f"superseded-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
        dest = out / moved
        try:
            dest.mkdir()
            for entry in sorted(out.iterdir()):
                if entry.name in _RESULT_ENTRIES or entry.name == RUN_FILE or \
                        (entry.name.startswith("manifest") and entry.name.endswith(".jsonl")):
                    entry.rename(dest / entry.name)
        except OSError as exc:
            raise OutputError(f"cannot move the earlier results into {dest}: {exc.strerror or exc}") from None
    try:
        atomic_write_bytes(run_file, to_json(run, indent=1, nonfinite="null").encode())
    except OSError as exc:
        raise OutputError(f"cannot write {run_file}: {exc.strerror or exc}") from None
    return moved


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
    # rows of older runs may quote undecodable names: write them as valid text
    w.writerows({k: printable(v) if isinstance(v, str) else v for k, v in r.items()} for r in rows)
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


__all__ = ["write_result", "inspect_folder", "list_images", "read_manifest", "write_summary", "IMAGE_SUFFIXES",
           "image_key", "key_path", "source_fingerprint", "is_run_folder", "RUN_MARKERS", "start_run",
           "run_differences", "VOLATILE_SETTINGS", "printable", "RUN_FILE"]
