"""crackess.Pipeline: the whole chain on full-resolution images, and its typed results."""

from typing import TYPE_CHECKING

from .result import Crack, CrackResult, measure_mask

if TYPE_CHECKING:  # editors and type checkers see the lazily exported names
    from .config import PipelineConfig
    from .chain import SHIPPED, WEIGHTS_DIR, Pipeline


def __getattr__(name):
    # Pipeline needs torch; the result types do not (the ONNX Runtime runner uses them without torch)
    if name in ("Pipeline", "SHIPPED", "WEIGHTS_DIR"):
        from . import chain  # lazy: the result types must stay importable without torch

        return getattr(chain, name)
    if name == "PipelineConfig":
        from .config import PipelineConfig  # lazy, as above

        return PipelineConfig
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["Pipeline", "PipelineConfig", "SHIPPED", "WEIGHTS_DIR", "CrackResult", "Crack", "measure_mask"]
