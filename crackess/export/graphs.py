"""The one ONNX export call crackess makes (either exporter), the op counter, and the ops TensorRT
refuses. The pipeline graph's input and output names are
:data:`crackess.export.ort.PIPELINE_INPUT` and ``PIPELINE_OUTPUTS`` (its runner needs them
without torch)."""

from __future__ import annotations

import collections
import os

import onnx
import torch
from torch import nn

from ..errors import ExportError
from .onnx_walk import subgraphs


# Ops that TensorRT rejects or that need data-dependent shapes.
FORBIDDEN_OPS = frozenset({"OneHot", "NonZero", "Unique", "Compress", "Loop", "If", "Scan", "SequenceConstruct"})


def export_onnx(module: nn.Module, args: tuple, path: str | os.PathLike, input_names, output_names,
                opset: int = 17, dynamic_axes: dict | None = None, custom_opsets: dict[str, int] | None = None,
                dynamo: bool = False) -> str:
    """Export with the TorchScript exporter (``dynamo=False``, the default) or through
    ``torch.export`` (``dynamo=True``: data-dependent loops are ``while_loop`` operators, and the
    graph is written at ``opset`` by the exporter's version converter; needs ``onnxscript``).

    The dynamo exporter was once seen to store large folded constants (hundreds of MB for one
    morphology op); ``docs/export.md`` records what it writes for today's graphs. Its per-node
    notes are dropped (:func:`_strip_node_metadata`).
    """
    module.eval()
    with torch.no_grad():
        if not dynamo:
            torch.onnx.export(module, args, os.fspath(path), dynamo=False, opset_version=opset,
                              input_names=list(input_names), output_names=list(output_names),
                              dynamic_axes=dynamic_axes, do_constant_folding=True, custom_opsets=custom_opsets)
            return os.fspath(path)
        try:
            import onnxscript  # noqa: F401 - the dynamo exporter's dependency, named in the error
        except ImportError:
            raise ExportError("the dynamo exporter needs the onnxscript package, a dependency of crackess "
                              "(pip install onnxscript), or pass exporter='torchscript'") from None
        program = torch.onnx.export(module, args, dynamo=True, opset_version=opset, input_names=list(input_names),
                                    output_names=list(output_names), verbose=False)
        if program is None:  # pragma: no cover - dynamo=True always returns a program
            raise ExportError("torch.onnx.export(dynamo=True) returned no program")
        _strip_node_metadata(program.model)
        program.save(os.fspath(path))
    return os.fspath(path)


def _strip_node_metadata(model) -> None:
    """Drop the dynamo exporter's per-node notes (the FX node, module path, name scopes and Python
    stack trace of every node): they made a tenth of the file, and the stack traces hold the
    exporting machine's source paths. ONNX Runtime and TensorRT read none of them."""
    import onnx_ir as ir  # onnxscript's dependency: loaded by dynamo exports only

    for node in ir.traversal.RecursiveGraphIterator(model.graph):
        node.metadata_props.clear()


def graph_op_types(path: str | os.PathLike) -> collections.Counter:
    """Count the op types of an ONNX graph, including nested subgraphs."""
    model = onnx.load(os.fspath(path), load_external_data=False)
    counts: collections.Counter = collections.Counter()

    def walk(graph):
        for node in graph.node:
            counts[node.op_type] += 1
            for sub in subgraphs(node):
                walk(sub)

    walk(model.graph)
    return counts


__all__ = ["export_onnx", "graph_op_types", "FORBIDDEN_OPS"]
