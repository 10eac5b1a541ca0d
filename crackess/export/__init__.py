"""Export: the single-graph ONNX pipeline, its TensorRT op check and the ONNX Runtime runner.

``export_pipeline`` / ``PipelineGraph`` need torch; ``OrtPipeline`` does not.
"""

_LAZY = {
    "export_pipeline": ".pipeline_graph", "PipelineGraph": ".pipeline_graph", "ExportReport": ".pipeline_graph",
    "weights_to_fp16": ".pipeline_graph", "OrtPipeline": ".ort", "check_trt_compatible": ".trt_ops",
    "TRT_ALLOWED_OPS": ".trt_ops",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib  # lazy names: the ONNX Runtime runner must import without torch

        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_LAZY)
