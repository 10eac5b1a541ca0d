"""The one loading path for model weights.

Every checkpoint in crackess is read here: ``torch.load`` with
``weights_only=True`` and ``map_location="cpu"``, so a file can never run
code when it is opened. Files written by the YOLOv8 trainer pickle whole
Python objects and need a restricted unpickler of their own; that lives in
:mod:`crackess.detect.checkpoint` (``YOLOv8.from_checkpoint`` picks the
right reader), and it too never imports or calls what a file names.

Our own files are plain dicts::

    {"format": "crackess", "format_version": 1, "arch": "edgesam",
     "config": {...}, "state_dict": {...}, "meta": {...}}
"""

from __future__ import annotations

import io
import os
import pickle
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import torch
from torch import nn

from ._files import atomic_write_bytes, check_input_file, ensure_writable_dir
from .errors import CheckpointError, CheckpointMismatchError, UnsafeCheckpointError

CRACKESS_FORMAT = "crackess"
FORMAT_VERSION = 1

# Wrappers that training frameworks put around the real weights.
_NEST_KEYS = ("state_dict", "model", "module", "ema", "model_state_dict", "net")
# Prefixes added by DataParallel / DDP / torch.compile.
_STRIP_PREFIXES = ("module.", "_orig_mod.")


@dataclass
class LoadReport:
    """What :func:`load_state_dict_checked` did."""

    loaded: int
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    ignored_missing: list[str] = field(default_factory=list)


def _as_path(path: str | os.PathLike) -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise CheckpointError(f"checkpoint path must be a str or os.PathLike, got {type(path).__name__}")
    return Path(path)


def read_checkpoint(path: str | os.PathLike) -> Any:
    """Read a checkpoint file safely and return the unpickled object.

    Uses ``torch.load(weights_only=True, map_location="cpu")``. Raises
    :class:`CheckpointError` for missing, empty or corrupt files and
    :class:`UnsafeCheckpointError` when the pickle names a global outside
    torch's weights-only allow-list (nothing it names is run).
    """
    p = check_input_file(path, "checkpoint", CheckpointError)
    size = p.stat().st_size
    _check_zip_members(p)
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        msg = str(exc)
        refused = _refused_global(msg)
        if refused is not None:
            raise UnsafeCheckpointError(
                f"refusing to load {p.name}: its pickle names the global {refused!r}, which is not "
                "plain tensor data. Nothing from the file was executed. If this is a YOLOv8 trainer "
                "file, load it with crackess.detect.YOLOv8.from_checkpoint.",
                global_name=refused,
            ) from None
        raise CheckpointError(f"cannot unpickle checkpoint {p.name}: {_first_line(msg)}") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError, KeyError, AttributeError, IndexError,
            TypeError, MemoryError, OverflowError) as exc:
        # A garbage file can fail anywhere inside the unpickler; every such failure means "not a checkpoint".
        raise CheckpointError(
            f"checkpoint {p.name} is corrupt or not a torch checkpoint ({size} bytes): "
            f"{type(exc).__name__}: {_first_line(str(exc))}"
        ) from None


MAX_MEMBER_BYTES = 1 << 30       # one zip member (a tensor storage); far above any model crackess loads


def _check_zip_members(p: Path) -> None:
    """Refuse, before torch reads anything, a zip whose members would inflate past a cap: torch
    itself writes them stored, so a compressed member that grows more than 64-fold is a bomb."""
    if not zipfile.is_zipfile(p):
        return
    try:
        with zipfile.ZipFile(p) as zf:
            infos = zf.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {p.name} is a damaged zip: {exc}") from None
    for info in infos:
        if info.file_size > MAX_MEMBER_BYTES:
            raise CheckpointError(f"checkpoint {p.name}: member {info.filename!r} declares {info.file_size} bytes, "
                                  f"above the cap of {MAX_MEMBER_BYTES} (crackess.checkpoints.MAX_MEMBER_BYTES)")
        if info.compress_type != zipfile.ZIP_STORED and info.file_size > 64 * max(info.compress_size, 1024):
            raise CheckpointError(f"checkpoint {p.name}: member {info.filename!r} inflates {info.compress_size} -> "
                                  f"{info.file_size} bytes; torch never compresses its members, refusing")


def _first_line(msg: str, limit: int = 300) -> str:
    line = msg.strip().splitlines()[0] if msg.strip() else ""
    return line[:limit]


def _refused_global(msg: str) -> str | None:
    # torch's weights-only unpickler reports e.g. "Unsupported global: GLOBAL __builtin__.print"
    marker = "GLOBAL "
    i = msg.find(marker)
    if i < 0:
        return None
    rest = msg[i + len(marker):].split()
    return rest[0].rstrip(".,:") if rest else None


def is_crackess_checkpoint(obj: Any) -> bool:
    return isinstance(obj, Mapping) and obj.get("format") == CRACKESS_FORMAT and "state_dict" in obj


def extract_state_dict(obj: Any, *, source: str = "checkpoint") -> dict[str, torch.Tensor]:
    """Find the tensor dict inside a loaded checkpoint object.

    Accepts a flat ``{name: tensor}`` dict, one nested under a common key
    (``state_dict``, ``model``, ``ema``, ...), or a crackess file.
    """
    if is_crackess_checkpoint(obj):
        obj = obj["state_dict"]
    for _ in range(3):
        if isinstance(obj, Mapping) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
            break
        if isinstance(obj, nn.Module):
            obj = obj.state_dict()
            continue
        if isinstance(obj, Mapping):
            for key in _NEST_KEYS:
                if isinstance(obj.get(key), (Mapping, nn.Module)):
                    obj = obj[key]
                    break
            else:
                break
        else:
            break
    if not isinstance(obj, Mapping) or not obj:
        raise CheckpointError(f"{source}: no state dict found (got {type(obj).__name__})")
    tensors = {k: v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    if not tensors:
        raise CheckpointError(f"{source}: the checkpoint holds no tensors")
    if len(tensors) != len(obj):
        bad = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
        raise CheckpointError(f"{source}: state dict entries that are not tensors: {bad[:5]}")
    return normalise_state_dict(tensors)


MAX_TENSOR_ELEMENTS = 1 << 28   # 268 M: a thousand times YOLOv8x's largest weight, far below memory


def normalise_state_dict(sd: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Strip wrapper prefixes and cast floating tensors to float32.

    A tensor of more than :data:`MAX_TENSOR_ELEMENTS` is refused before anything is copied: a
    kilobyte-sized file can declare a zero-stride view of billions of elements, which a cast
    would then allocate in full."""
    out: dict[str, torch.Tensor] = {}
    for k, v in sd.items():
        if not isinstance(k, str):
            raise CheckpointError(f"state dict key {k!r:.80} is not a string")
        if v.numel() > MAX_TENSOR_ELEMENTS:
            raise CheckpointError(f"state dict entry {k!r} declares {v.numel()} elements, above the cap of "
                                  f"{MAX_TENSOR_ELEMENTS} (crackess.checkpoints.MAX_TENSOR_ELEMENTS); refusing")
        for pre in _STRIP_PREFIXES:
            while k.startswith(pre):
                k = k[len(pre):]
        if v.is_floating_point():
            v = v.float()
        out[k] = v
    return out


def load_state_dict_checked(
    module: nn.Module,
    state_dict: Mapping[str, torch.Tensor],
    *,
    model_name: str,
    may_be_missing: Iterable[str] = ("num_batches_tracked",),
    hint: str = "",
) -> LoadReport:
    """Load strictly, with one clear error listing every problem.

    Keys ending in a name from ``may_be_missing`` (by default BatchNorm's
    ``num_batches_tracked``, which has no effect at inference) may be
    absent from the file. Everything else must match in name and shape.
    """
    own = module.state_dict()
    suffixes = tuple(may_be_missing)
    missing = [k for k in own if k not in state_dict]
    ignored = [k for k in missing if k.rsplit(".", 1)[-1] in suffixes]
    missing = [k for k in missing if k not in ignored]
    unexpected = [k for k in state_dict if k not in own]
    shape_mismatch = [
        (k, tuple(state_dict[k].shape), tuple(own[k].shape))
        for k in own
        if k in state_dict and tuple(state_dict[k].shape) != tuple(own[k].shape)
    ]
    if missing or unexpected or shape_mismatch:
        raise CheckpointMismatchError(model_name, missing, unexpected, shape_mismatch, hint)
    for k, v in state_dict.items():
        # a NaN or infinite weight loads silently and then gives empty masks or no boxes at all
        if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all()):
            bad = int((~torch.isfinite(v)).sum())
            raise CheckpointError(f"{model_name}: weight {k!r} holds {bad} non-finite value(s) (NaN or infinity); "
                                  "the file is corrupt or its training diverged")
    to_load = dict(state_dict)
    for k in ignored:
        to_load[k] = own[k]
    for k, v in to_load.items():
        if own[k].dtype != v.dtype:
            to_load[k] = v.to(own[k].dtype)
    module.load_state_dict(to_load, strict=True)
    return LoadReport(loaded=len(state_dict), ignored_missing=ignored)


def make_checkpoint(arch: str, state_dict: Mapping[str, torch.Tensor], config: Mapping[str, Any] | None = None,
                    meta: Mapping[str, Any] | None = None, half: bool = False) -> dict[str, Any]:
    """Build a crackess checkpoint dict (plain data, loads with weights_only)."""
    sd = {}
    for k, v in state_dict.items():
        v = v.detach().cpu()
        if half and v.is_floating_point():
            v = v.half()
        sd[k] = v.clone()
    return {
        "format": CRACKESS_FORMAT,
        "format_version": FORMAT_VERSION,
        "arch": arch,
        "config": dict(config or {}),
        "state_dict": sd,
        "meta": dict(meta or {}),
    }


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to a temporary file in the same folder, fsync, then rename.

    A crash at any moment leaves either the old file or the new one, never a
    truncated mix.
    """
    p = _as_path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(p, buf.getvalue())
    return p


__all__ = [
    "LoadReport",
    "read_checkpoint",
    "extract_state_dict",
    "normalise_state_dict",
    "load_state_dict_checked",
    "make_checkpoint",
    "atomic_save",
    "atomic_write_bytes",
    "ensure_writable_dir",
    "is_crackess_checkpoint",
]
