"""Crash-safe file writing (no torch needed: used by the image I/O and the ONNX runner too)."""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
from pathlib import Path
from typing import Any

from .errors import InputError, OutputError


def _as_path(path: str | os.PathLike) -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise InputError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    return Path(path)


def check_input_file(path: Any, what: str, error: type[Exception] = InputError) -> Path:
    """``path`` as a ``Path`` to an existing, non-empty regular file, or ``error`` naming the
    problem (not a path, missing, a folder, empty). The one place these rules live: images,
    masks and checkpoints are checked the same way."""
    if not isinstance(path, (str, os.PathLike)):
        raise error(f"{what} path must be a str or os.PathLike, got {type(path).__name__}")
    p = Path(path)
    if not p.exists():
        raise error(f"{what} file not found: {p}")
    if p.is_dir():
        raise error(f"{what} path is a directory, not a file: {p}")
    if p.stat().st_size == 0:
        raise error(f"{what} file is empty (0 bytes): {p}")
    return p


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def to_json(obj: Any, *, indent: int | None = None, nonfinite: str = "error", default: Any = None) -> str:
    """Strict JSON text: NaN and infinity are not JSON, so they never reach a file.

    ``nonfinite="error"`` (results a user reads) raises :class:`OutputError`; ``"null"`` (logs
    of a run, where a diverged loss must not stop it) writes them as ``null``.
    """
    if nonfinite not in ("error", "null"):
        raise InputError(f"nonfinite must be 'error' or 'null', got {nonfinite!r}")
    if nonfinite == "null":
        obj = _finite(obj)
    try:
        return json.dumps(obj, indent=indent, allow_nan=False, default=default)
    except ValueError as e:
        raise OutputError(f"refusing to write non-finite numbers (NaN or infinity) as JSON: {e}") from None


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def loads_strict(text: str | bytes) -> Any:
    """Parse JSON as the standard defines it: ``NaN`` and ``Infinity`` (which Python's ``json``
    accepts) and nesting too deep to parse raise ``ValueError``, like any other text that is not
    JSON. For files crackess reads back and that others may have written (manifests, run records,
    result JSON): a value that could never have been written must not be half-trusted."""
    try:
        return json.loads(text, parse_constant=_no_constant)
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None


_TEMP_SUFFIX = ".tmp"


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of a whole file, hex, read a megabyte at a time (``OSError`` as raised)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _open_temp(p: Path) -> tuple[int, str]:
    """A new temporary file beside ``p`` (``.<name>.<8 random>.tmp``, the rule :func:`temp_target`
    reads back), open, with the permissions a plain ``open()`` would give (mkstemp makes 0600)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=_TEMP_SUFFIX, dir=p.parent)
    try:
        os.chmod(tmp, 0o666 & ~_umask())
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    return fd, tmp


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    p = _as_path(path)
    fd, tmp = _open_temp(p)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:
        dfd = os.open(p.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return p


# the names atomic_write_bytes gives its temporary files: ".<name>.", mkstemp's 8 random
# characters, _TEMP_SUFFIX
_TEMP_NAME = re.compile(r"^\.(.+)\.[A-Za-z0-9_]{8}" + re.escape(_TEMP_SUFFIX) + "$")
#: the bytes a temporary file's name adds to its target's: "." before, "." + 8 random + ".tmp" after
TEMP_NAME_EXTRA = 1 + 1 + 8 + len(_TEMP_SUFFIX)


def temp_target(name: str) -> str | None:
    """The file name whose temporary file (:func:`atomic_write_bytes`, :func:`temp_path`) is
    called ``name``, or None when ``name`` is not such a temporary file."""
    m = _TEMP_NAME.match(name)
    return m.group(1) if m else None


def temp_path(path: str | os.PathLike) -> Path:
    """A new, empty temporary file beside ``path``, named by the same rule as
    :func:`atomic_write_bytes`' (so :func:`remove_stale_temps` finds it after a crash), for
    writers that need a path rather than bytes; move it over ``path`` with ``os.replace``."""
    fd, tmp = _open_temp(_as_path(path))
    os.close(fd)
    return Path(tmp)


def remove_stale_temps(folder: str | os.PathLike) -> list[Path]:
    """Delete the temporary files that :func:`atomic_write_bytes` left in ``folder`` when its
    process was killed mid-write (each as large as the file it was writing); return them.

    Call it only where no other process is writing into ``folder`` at the same time (a run
    folder at the start of a run), since their temporary files look the same.
    """
    p = _as_path(folder)
    gone = []
    for f in sorted(p.iterdir()) if p.is_dir() else []:
        if _TEMP_NAME.match(f.name) and f.is_file() and not f.is_symlink():
            try:
                f.unlink()
                gone.append(f)
            except FileNotFoundError:
                pass
    return gone


def ensure_writable_dir(path: str | os.PathLike, what: str = "output folder") -> Path:
    """Create ``path`` and prove it writable now, so a run fails before its work, not after."""
    p = _as_path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise OutputError(f"cannot write to {what} {p}: {exc.strerror or exc}") from None
    return p


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


__all__ = ["atomic_write_bytes", "ensure_writable_dir", "remove_stale_temps", "loads_strict", "temp_path",
           "temp_target", "TEMP_NAME_EXTRA"]
