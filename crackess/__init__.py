"""crackess: self-prompting concrete crack segmentation for edge devices.

The chain is YOLOv8 boxes -> EdgeSAM masks -> CMRM point refinement; see
``docs/architecture.md``.
"""

from typing import TYPE_CHECKING

from ._version import __version__
from .errors import (
    CheckpointError,
    CheckpointMismatchError,
    CrackessError,
    DataError,
    ExportError,
    ImageError,
    ImageReadError,
    InputError,
    OutputError,
    PromptError,
    UnsafeCheckpointError,
)
from .runtime import tune_allocator

if TYPE_CHECKING:  # editors and type checkers see the lazily exported names
    from .pipeline import Crack, CrackResult, Pipeline, PipelineConfig


def __getattr__(name: str):
    # Lazy, so `import crackess` (and the CLI's start-up) does not pay for torch until needed.
    if name in ("Pipeline", "PipelineConfig", "CrackResult", "Crack"):
        from . import pipeline  # lazy: importing crackess must not pay for torch

        return getattr(pipeline, name)
    raise AttributeError(f"module 'crackess' has no attribute {name!r}")


__all__ = [
    "__version__",
    "Pipeline",
    "PipelineConfig",
    "CrackResult",
    "Crack",
    "CrackessError",
    "InputError",
    "ImageError",
    "PromptError",
    "ImageReadError",
    "DataError",
    "CheckpointError",
    "CheckpointMismatchError",
    "UnsafeCheckpointError",
    "ExportError",
    "OutputError",
    "tune_allocator",
]
