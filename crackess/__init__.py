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

__all__ = [
    "__version__",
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
