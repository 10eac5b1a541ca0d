"""Resumable batch inspection of a folder of frames (the result files are written by
:meth:`~crackess.pipeline.result.CrackResult.save`, the manifest is :mod:`.manifest`, the summary
:mod:`.summary`).

Every file is written atomically (temporary file, fsync, rename), so a
crash or ``kill -9`` leaves either the previous state or the complete new
file. The inspection manifest is JSON Lines, one line per image, appended
only after that image's files are in place; on resume, a torn last line is
dropped.

A run holds its folder's locks before it writes anything there, and checks
before every write that the folder is still the one it locked
(:class:`~crackess.inspect.runfile.RunLock`): a second run is refused before
it changes anything, and a run whose folder was deleted stops instead of
making a new one.

A resume checks what it skips. An image counts as done only when its last
manifest line says ``ok``, names the result files this version gives its key
(inside the output folder), those files have the size and SHA-256 recorded in
that line, and its source file has the size, modification time and content
fingerprint (BLAKE2b of its size and its first and last 64 KiB) recorded
there too. Anything else is inspected again: images that failed, whose
results were deleted, truncated or replaced, or whose file was replaced.
:func:`inspect_folder` returns how many were redone, and why. The manifest is
read as untrusted input (:func:`read_manifest`): a line that is not a row of
a run is ignored with a note, never the end of the run.

Image keys and result names are in :mod:`crackess.inspect.keys`: keys are
paths relative to the input folder, one-to-one with the file names' bytes;
result names are bounded so that every legal input name can be written.

Inputs are only frames: a folder that holds a crackess run (a ``run.json`` or
a manifest) is not searched for images, wherever it lies in the input, and
is refused as the input itself.
"""

from __future__ import annotations

import errno
import os
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from .._files import temp_target
from ..data.datasets import IMAGE_EXTENSIONS
from ..data.io import read_image
from ..errors import CrackessError, DataError, OutputError
from ..metrics.distress import DistressRules
from ..pipeline.result import CrackResult, WrittenFiles
from .keys import image_key, inside, key_path, printable, result_stem, within
from .manifest import (RESULT_FILES, _append, _redo_reason, _rewrite_manifest, read_manifest, source_fingerprint,
                       valid_scale)
from .summary import write_summary
from .runfile import (RESULT_ENTRIES, RUN_FILE, RUN_MARKERS, VOLATILE_SETTINGS, RunLock, _lock_output,
                      is_run_folder, run_differences, start_run)

#: the image files a folder run reads: the data stage's list
IMAGE_SUFFIXES = IMAGE_EXTENSIONS
# Write errors that belong to one file's name, not to the folder or the disk: that frame fails,
# the run goes on (every other error stops it: nothing later could be written either).
_NAME_ERRNOS = frozenset({errno.ENAMETOOLONG, errno.EILSEQ, errno.EINVAL})

# the old private names, kept for code that imported them
_stem_for = result_stem
_RESULT_ENTRIES = RESULT_ENTRIES


def write_result(result: CrackResult, image: np.ndarray, out_dir: str | os.PathLike, stem: str, *,
                 create: bool = True) -> WrittenFiles:
    """``<stem>_mask.png``, ``<stem>_overlay.png`` and ``<stem>.json`` in ``out_dir``, with the
    size and SHA-256 of each (what a resume checks before it trusts them): :meth:`CrackResult.save`
    with the image, which an inspection always has."""
    files = result.save(out_dir, stem, image, create=create)
    assert files.overlay is not None  # (an image was given)
    return files


def _run_folder_holding(root: Path) -> tuple[Path, bool] | None:
    """The crackess run folder that ``root`` is (``(root, True)``) or lies in the output of
    (``(run, False)``: its results, report files or a superseded run), else None."""
    if is_run_folder(root):
        return root, True
    try:
        full = root.resolve()
    except (OSError, RuntimeError):
        return None
    for parent in full.parents:
        first = full.relative_to(parent).parts[0]
        if (first in RESULT_ENTRIES or first.startswith("superseded-")) and is_run_folder(parent):
            return parent, False
    return None


def list_images(folder: str | os.PathLike, exclude: str | os.PathLike | None = None,
                skipped: list[Path] | None = None) -> list[Path]:
    """Image files under ``folder`` (recursive), in a stable sorted order.

    Files under ``exclude`` (the output folder, when it lies inside ``folder``) are left out,
    and so is every folder below ``folder`` that holds a crackess run (:func:`is_run_folder`),
    so a rerun never inspects its own results or an earlier run's. Those folders are appended
    to ``skipped`` when it is given. A ``folder`` that is itself a run's output, or lies in one
    (its ``results/``), is refused with :class:`DataError`: its masks and overlays are not frames.
    """
    root = Path(folder)
    if not root.is_dir():
        raise DataError(f"input folder not found or not a folder: {root}")
    holder = _run_folder_holding(root)
    if holder is not None:
        run, itself = holder
        raise DataError(f"the input folder {printable(str(root))} " + (
            "holds a crackess run (run.json or a manifest), not frames" if itself else
            f"lies in the output of the crackess run {printable(str(run))}, not among frames")
            + ": give the folder of the frames")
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


def _check_type(out_dir: object) -> Path:
    if not isinstance(out_dir, (str, os.PathLike)):
        raise OutputError(f"output folder must be a str or os.PathLike, got {type(out_dir).__name__}")
    return Path(out_dir)


def _make_out(out_dir: str | os.PathLike) -> Path:
    """Create the output folder (the only write before its lock: the lock file lives there)."""
    p = _check_type(out_dir)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot write to output folder {p}: {exc.strerror or exc}") from None
    return p


def _writable_out(out_dir: str | os.PathLike) -> Path:
    """Create ``out_dir`` and prove it writable now, so a run fails before its work, not after.

    The probe file has a unique name, so processes sharing one output folder
    (ranks of a split run) cannot remove each other's probe.
    """
    p = _make_out(out_dir)
    try:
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
        target = temp_target(p.name)
        if target is not None and target in names:
            try:
                p.unlink()
                n += 1
            except FileNotFoundError:
                pass
    return n


def inspect_folder(pipe, folder: str | os.PathLike, out_dir: str | os.PathLike, *, mm_per_px: float | None = None,
                   keys: list[str] | None = None, manifest_name: str = "manifest.jsonl", progress: bool = True,
                   summarise: bool = True, run: dict | None = None, new_settings: bool = False,
                   started: Callable[[], None] | None = None, roi: np.ndarray | None = None,
                   distress: DistressRules | None = None) -> dict:
    """Run ``pipe`` on every image of ``folder``; resumable.

    ``roi`` (an ``(H, W)`` bool mask, True = inspect) is passed to every call,
    ``pipe(image, mm_per_px=..., roi=roi)`` (a frame of another size is that frame's error);
    ``distress`` types every result's cracks by those rules (:meth:`CrackResult.classified`)
    instead of the defaults. Record both in ``run`` (``roi``, ``distress``): they change the results.

    ``keys`` restricts the run to these image keys (paths relative to
    ``folder``), e.g. one rank's share. ``run``, a ``run.json`` record, makes
    the folder this run's first (:func:`~crackess.inspect.runfile.start_run`,
    with ``new_settings``), under the folder's lock like every other write;
    ``started`` is called once that is done (torchrun's rank 0 lets the other
    ranks go on). Returns counts of this call, with ``superseded`` (where
    ``--new-settings`` moved earlier results) and ``notes`` (what was found
    wrong in the folder and how it was handled).
    """
    root = Path(folder)
    out = _check_type(out_dir)
    _check_out_outside(root, out)
    skipped_runs: list[Path] = []
    images = list_images(root, exclude=out, skipped=skipped_runs)
    out = _make_out(out)
    lock = RunLock(out, manifest_name)
    try:
        _writable_out(out)
        moved = start_run(out, run, new_settings=new_settings, alone=lock.alone) if run is not None else None
        lock.share()
        if started is not None:
            started()
        counts = _inspect(pipe, root, images, out, mm_per_px, keys, manifest_name, progress, summarise, lock,
                          roi, distress)
    finally:
        lock.close()
    counts["superseded"] = moved
    counts["skipped_run_folders"] = [p.relative_to(root).as_posix() for p in skipped_runs]
    return counts


def _inspect(pipe, root: Path, images: list[Path], out: Path, mm_per_px, keys, manifest_name: str, progress: bool,
             summarise: bool, lock: RunLock, roi: np.ndarray | None = None,
             distress: DistressRules | None = None) -> dict:
    by_key = {image_key(p, root): p for p in images}
    todo_keys = list(by_key)
    if keys is not None:
        wanted = set(keys)
        todo_keys = [k for k in todo_keys if k in wanted]
    manifest = out / manifest_name
    results = out / "results"
    if results.is_symlink() or (results.exists() and not within(out, results)):
        raise OutputError(f"{results} is a link out of the output folder: a run writes only inside {out}")
    notes: list[str] = []
    done = read_manifest(manifest, notes)
    scales = {r["mm_per_px"] for r in done.values()
              if r.get("status") == "ok" and "mm_per_px" in r and valid_scale(r["mm_per_px"])}
    if scales - {mm_per_px}:
        raise OutputError(f"{out} holds results made with mm_per_px={sorted(scales, key=str)}, and this run uses "
                          f"{mm_per_px}: one run has one unit. Use another output folder, or start the results "
                          "over (crackess inspect --new-settings)")
    # Compact once: drops a torn line, lines that are not rows, and duplicates from earlier crashes.
    lock.check()
    _rewrite_manifest(manifest, done.values())
    path_notes: list[str] = []
    reasons = {k: _redo_reason(done.get(k), by_key[k], out, k, path_notes) for k in todo_keys}
    notes += path_notes[:5] + ([f"+{len(path_notes) - 5} more manifest lines named files outside {out}"]
                               if len(path_notes) > 5 else [])
    todo = [k for k in todo_keys if reasons[k] is not None]
    redone: dict[str, int] = {}
    for k in todo:
        why = reasons[k]
        if why != "new" and why is not None:
            redone[why] = redone.get(why, 0) + 1
    # A kill -9 inside an atomic write leaves its temporary file; clear ours.
    _remove_stale_temps(out, {manifest_name})
    _remove_stale_temps(results, {f"{result_stem(k)}{end}" for k in todo for end in RESULT_FILES.values()})
    try:
        results.mkdir(exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot write to output folder {out}: {exc.strerror or exc}") from None
    counts: dict = {"total": len(todo_keys), "skipped": len(todo_keys) - len(todo), "ok": 0, "error": 0,
                    "redone": redone, "notes": notes}
    for key in tqdm(todo, desc="inspect", disable=not progress, dynamic_ncols=True):
        t0 = time.perf_counter()
        row: dict = {"image": key}
        path = by_key[key]
        try:
            source = source_fingerprint(path)
            img = read_image(path)
            res = pipe(img, mm_per_px=mm_per_px) if roi is None else pipe(img, mm_per_px=mm_per_px, roi=roi)
            if distress is not None:
                res = res.classified(distress)
            lock.check()
            files = write_result(res, img, results, result_stem(key), create=False)
            assert files.overlay is not None  # (write_result always draws it)
            row.update(status="ok", cracks=res.num_cracks, crack_pixels=int(res.mask.sum()),
                       total_length_px=round(float(sum(c.length_px for c in res.cracks)), 2),
                       max_width_px=round(float(max((c.max_width_px for c in res.cracks), default=0.0)), 2),
                       mask=files.mask.relative_to(out).as_posix(), json=files.json.relative_to(out).as_posix(),
                       overlay=files.overlay.relative_to(out).as_posix(), source=source,
                       mm_per_px=mm_per_px, files=files.digests)
            counts["ok"] += 1
        except OutputError as exc:
            if exc.errno not in _NAME_ERRNOS:
                raise  # a full or read-only disk stops the run: nothing later could be written either
            # this frame's name cannot be written here: the frame fails, the run goes on
            row.update(status="error", error=printable(f"OutputError: {exc}"))
            counts["error"] += 1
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
        lock.check()
        try:
            _append(manifest, row)
        except OSError as exc:
            raise OutputError(f"cannot append to {manifest}: {exc.strerror or exc}") from None
    redid = any(done.get(k) is not None for k in todo)
    if redid or summarise:
        final = read_manifest(manifest)
        lock.check()
        if redid:
            # a redone image has a newer line: keep one line per image
            _rewrite_manifest(manifest, final.values())
        if summarise:
            write_summary(out, final.values())
    return counts


def _check_out_outside(root: Path, out: Path) -> None:
    """The output folder may sit inside the input folder (its files are then skipped), but it must
    not be the input folder or hold it: the run would then skip every image as its own output."""
    r, o = root.resolve(), out.resolve()
    if o == r or o in r.parents:
        raise OutputError(f"the output folder {out} is the input folder or contains it; write to a folder "
                          f"outside {root}, or to a new subfolder of it")



__all__ = ["write_result", "inspect_folder", "list_images", "read_manifest", "write_summary", "IMAGE_SUFFIXES",
           "image_key", "key_path", "source_fingerprint", "is_run_folder", "RUN_MARKERS", "start_run",
           "run_differences", "VOLATILE_SETTINGS", "printable", "RUN_FILE", "result_stem", "inside", "within",
           "valid_scale", "RESULT_FILES", "RunLock", "WrittenFiles"]
