"""Names in an inspection run: image keys, result file names, and paths read back from a run folder.

Image keys are paths relative to the input folder. A file name the file system holds as bytes
that are not UTF-8 (an old network share's Latin-1 ``café.jpg``) gets its undecodable bytes
written ``%XX`` and a literal ``%`` written ``%25``: one-to-one, valid text in every manifest,
CSV, JSON and report (:func:`image_key`, :func:`key_path`).

Result names are bounded (:func:`result_stem`): every legal input name, however long, gives
result files whose names fit the file system's limit of :data:`NAME_MAX` bytes, temporary files
included, and no two keys share one.

Paths read from a run folder (the manifest, ``run.json``, result JSON) are untrusted: anyone
may have written the folder. :func:`inside` resolves such a path and refuses it unless it stays
inside the folder it belongs to, so a tampered manifest can neither make a resume trust files
elsewhere nor make a report copy them.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from .._files import TEMP_NAME_EXTRA
from ..errors import DataError

#: The longest file name (bytes) of the file systems crackess writes to: ext4, XFS, Btrfs, ZFS,
#: NTFS and APFS all stop at 255.
NAME_MAX = 255
#: The longest ending a result file gets, and what ``atomic_write_bytes`` adds for its temporary
#: file (``.`` before; ``.``, 8 random characters and ``.tmp`` after).
_LONGEST_END = "_overlay.png"
#: The longest result stem, in bytes: its longest file's temporary name is then NAME_MAX.
STEM_MAX = NAME_MAX - len(_LONGEST_END.encode()) - TEMP_NAME_EXTRA
# Marks a shortened stem. An escaped key never holds it: each of its "%" starts "%25" or "%2F".
_SHORTENED = "%#"
_DIGEST_CHARS = 20          # 80 bits of SHA-256: no two keys of any folder meet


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
            buf += key[i].encode("utf-8", "surrogatepass")
            i += 1
    return root / os.fsdecode(bytes(buf))


def _is_hex(s: str) -> bool:
    return len(s) == 2 and all(c in "0123456789abcdefABCDEF" for c in s)


def _nbytes(text: str) -> int:
    return len(text.encode("utf-8", "surrogatepass"))


def result_stem(key: str) -> str:
    """The output name of an image key: the whole key, extension included, with ``%`` and ``/``
    percent-encoded, while that fits; else its first bytes, ``%#`` and 20 hex digits of the
    SHA-256 of the full key.

    Every stem is at most :data:`STEM_MAX` bytes, so ``<stem>_overlay.png`` and its temporary
    file fit :data:`NAME_MAX` for any input name (a 240-byte name, a CJK one, a Latin-1 one whose
    bytes grow to ``%25XX``). The map is one-to-one: escaping is, a shortened stem holds ``%#``
    that no escaped key holds, and two shortened stems differ in their hash. So ``a.jpg`` and
    ``a.png``, or ``sub/x.png`` and ``sub__x.png``, never share results; a stem that was not
    shortened reads back as its key (``urllib.parse.unquote``).
    """
    stem = key.replace("%", "%25").replace("/", "%2F")
    if _nbytes(stem) <= STEM_MAX:
        return stem
    digest = hashlib.sha256(key.encode("utf-8", "surrogatepass")).hexdigest()[:_DIGEST_CHARS]
    budget = STEM_MAX - len(_SHORTENED) - _DIGEST_CHARS
    head, used = [], 0
    for ch in stem:                         # whole characters: the prefix stays valid text
        n = _nbytes(ch)
        if used + n > budget:
            break
        head.append(ch)
        used += n
    return "".join(head) + _SHORTENED + digest


def inside(root: Path, rel: object, what: str) -> Path:
    """``root / rel`` for a path ``rel`` read from a run folder, or :class:`DataError` naming it.

    ``rel`` must be a relative path (text) that, with every symbolic link and ``..`` resolved,
    stays inside ``root``: a manifest line, ``run.json`` or result JSON is read as untrusted
    input, and one that names ``../secret.jpg``, ``/etc/x`` or a link out of the folder must not
    make a resume trust that file or a report copy it.
    """
    if not isinstance(rel, str) or not rel:
        raise DataError(f"{what} is not a file name: {printable(repr(rel))[:200]}")
    if "\x00" in rel:
        raise DataError(f"{what} {printable(repr(rel))[:200]} holds a NUL byte")
    p = Path(rel)
    if p.is_absolute():
        raise DataError(f"{what} {printable(rel)[:200]!r} is an absolute path; a run names its files "
                        f"relative to its folder")
    full = root / p
    if not within(root, full):
        raise DataError(f"{what} {printable(rel)[:200]!r} lies outside {printable(str(root))}")
    return full


def within(root: Path, path: Path) -> bool:
    """True when ``path``, with links and ``..`` resolved, is ``root`` or lies below it."""
    try:
        base, full = root.resolve(), path.resolve()
    except (OSError, RuntimeError, ValueError):   # a link loop, a NUL byte
        return False
    return full == base or base in full.parents


__all__ = ["image_key", "key_path", "printable", "result_stem", "inside", "within", "NAME_MAX", "STEM_MAX"]
