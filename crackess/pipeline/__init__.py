"""crackess.Pipeline: the whole chain on full-resolution images, and its typed results."""

from .result import Crack, CrackResult, measure_mask


def __getattr__(name):
    # Pipeline needs torch; the result types do not (the ONNX Runtime runner uses them without torch)
    if name in ("Pipeline", "SHIPPED", "WEIGHTS_DIR"):
        from . import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["Pipeline", "CrackResult", "Crack", "measure_mask"]
