"""One switch tells eager calls from recorded ones, for every way torch records a graph."""

from __future__ import annotations

import io

import onnx
import torch

from crackess.graph import is_exporting


class _Probe(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + 1 if is_exporting() else x - 1


def test_eager_calls_are_not_exporting():
    assert not is_exporting()
    assert _Probe()(torch.zeros(1)).item() == -1


def test_jit_trace_onnx_export_and_torch_export_all_count():
    x = torch.zeros(2)
    if hasattr(torch.jit, "trace"):           # torch 2.16 removed torch.jit.trace (its ONNX exporter still traces)
        assert torch.jit.trace(_Probe(), x)(x).tolist() == [1.0, 1.0]
    buf = io.BytesIO()
    torch.onnx.export(_Probe(), (x,), buf, dynamo=False)
    ops = [n.op_type for n in onnx.load_from_string(buf.getvalue()).graph.node]
    assert "Add" in ops and "Sub" not in ops
    ep = torch.export.export(_Probe(), (x,))
    assert ep.module()(x).tolist() == [1.0, 1.0]
