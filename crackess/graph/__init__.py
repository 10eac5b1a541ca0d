"""Graph tools: the one test for "is this call being recorded into a graph?", and the helpers
that shape what a recorded graph holds (:mod:`.rows`: sub-batches of the rows a mask picks;
:mod:`.chunks`: markers the exporter turns into a ``Loop`` over chunks of tiles).

Code that must behave differently while it is traced or exported (skip a data-dependent check,
keep every tile, take the loop that ONNX can express) asks :func:`is_exporting`, and nothing else.
"""

from __future__ import annotations

import warnings
from typing import Any

import torch


def is_exporting() -> bool:
    """True while torch records this call into a graph rather than running it: ``torch.jit.trace``,
    the TorchScript ONNX exporter (``torch.onnx.export(..., dynamo=False)``), and the compilers
    behind ``torch.export`` and ``torch.compile``.

    In a recorded graph a Python ``if`` on a tensor's value is frozen to the example's answer, so
    the eager-only branches (value checks that raise, sub-batches sized by data, chunked CPU loops)
    are skipped there.
    """
    return bool(torch.jit.is_tracing() or torch.onnx.is_in_onnx_export() or torch.compiler.is_compiling())


def is_dynamo_tracing() -> bool:
    """True while ``torch.export`` (and so ``torch.onnx.export(..., dynamo=True)``) or
    ``torch.compile`` traces this call: the graphs whose data-dependent loops are written with
    torch's loop operator (``torch._higher_order_ops.while_loop``, an ONNX ``Loop``), not with
    TorchScript, which they cannot trace."""
    return bool(torch.compiler.is_compiling())


def torchscript_unit(source: str) -> Any:
    """``torch.jit.CompilationUnit(source)``: the TorchScript functions that the TorchScript ONNX
    exporter records as ONNX ``Loop`` s (CMRM's labelling rounds and erosion rows), compiled only
    when such an export first needs them.

    From torch 2.16 compiling them warns that ``torch.jit.script`` is deprecated, once per unit, in
    the middle of an export: that notice is held back here, because the exporter itself already
    tells the user that the TorchScript exporter is deprecated (its own DeprecationWarning, which
    reaches them), and ``export_pipeline(..., exporter="dynamo")`` is the path without TorchScript.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"`torch\.jit\.script` is deprecated", category=FutureWarning)
        return torch.jit.CompilationUnit(source)


__all__ = ["is_exporting", "is_dynamo_tracing", "torchscript_unit"]
