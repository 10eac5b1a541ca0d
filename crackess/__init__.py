"""crackess: self-prompting concrete crack segmentation for edge devices.

The chain is YOLOv8 boxes -> EdgeSAM masks -> CMRM point refinement; see
``docs/architecture.md``.
"""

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

__version__ = "0.1.0"


def __getattr__(name: str):
    # Lazy, so `import crackess` (and the CLI's start-up) does not pay for torch until needed.
    if name in ("Pipeline", "CrackResult", "Crack"):
        from . import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'crackess' has no attribute {name!r}")


__all__ = [
    "__version__",
    "Pipeline",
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
]
