"""Every error crackess raises on purpose derives from :class:`CrackessError`.

Errors about the caller's input also derive from :class:`ValueError` (or
:class:`OSError` for files), so code that already catches the builtin
exceptions keeps working.
"""

from __future__ import annotations

from typing import Iterable, Sequence


class CrackessError(Exception):
    """Base class of all crackess errors."""


class InputError(CrackessError, ValueError):
    """An argument has the wrong type, shape, dtype, range or size."""


class ImageError(InputError):
    """An image array or tensor cannot be used as an RGB image."""


class PromptError(InputError):
    """Point or box prompts are missing, malformed or inconsistent."""


class ImageReadError(CrackessError, OSError):
    """An image file could not be read or decoded (missing, corrupt, too large)."""


class DataError(CrackessError):
    """A dataset folder is missing files, has mismatched pairs or is empty."""


class CheckpointError(CrackessError):
    """A checkpoint file cannot be read or does not fit the model."""


class UnsafeCheckpointError(CheckpointError):
    """A pickled checkpoint names a global outside the allow-list.

    Nothing the file names is imported or executed; ``global_name`` holds
    the refused ``module.name``.
    """

    def __init__(self, message: str, global_name: str | None = None):
        super().__init__(message)
        self.global_name = global_name


class CheckpointMismatchError(CheckpointError):
    """The checkpoint's keys or shapes do not match the model.

    Attributes ``missing``, ``unexpected`` and ``shape_mismatch`` list the
    offending keys (``shape_mismatch`` as ``(key, checkpoint_shape,
    model_shape)`` tuples).
    """

    def __init__(
        self,
        model_name: str,
        missing: Sequence[str] = (),
        unexpected: Sequence[str] = (),
        shape_mismatch: Sequence[tuple[str, tuple, tuple]] = (),
        hint: str = "",
    ):
        self.missing = list(missing)
        self.unexpected = list(unexpected)
        self.shape_mismatch = list(shape_mismatch)
        parts = [f"checkpoint does not fit {model_name}:"]
        if self.missing:
            parts.append(f"{len(self.missing)} missing key(s): {_preview(self.missing)}")
        if self.unexpected:
            parts.append(f"{len(self.unexpected)} unexpected key(s): {_preview(self.unexpected)}")
        if self.shape_mismatch:
            shown = [f"{k} (file {tuple(a)} vs model {tuple(b)})" for k, a, b in self.shape_mismatch]
            parts.append(f"{len(shown)} shape mismatch(es): {_preview(shown)}")
        if hint:
            parts.append(hint)
        super().__init__(" ".join(parts))


class ExportError(CrackessError):
    """A model could not be exported, or the exported graph failed a check."""


class OutputError(CrackessError, OSError):
    """Results could not be written (read-only or missing folder, disk full)."""


def _preview(items: Iterable[str], limit: int = 8) -> str:
    items = list(items)
    shown = ", ".join(items[:limit])
    return shown + (f", ... (+{len(items) - limit} more)" if len(items) > limit else "")


__all__ = [
    "CrackessError",
    "InputError",
    "ImageError",
    "PromptError",
    "ImageReadError",
    "DataError",
    "CheckpointError",
    "UnsafeCheckpointError",
    "CheckpointMismatchError",
    "ExportError",
    "OutputError",
]
