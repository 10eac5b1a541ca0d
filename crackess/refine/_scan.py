"""Prefix scans on ``(B, ..., L)`` tensors, shared by the erosion, labelling and Algorithm 2 steps.

Every scan is written as shifts (one ``Pad`` each) and elementwise minima or maxima, doubling the
step, so it exports to static ONNX ops without tensor-sized constants.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# Distance that stands for "no background on this side": above every kernel half-width, exact in float32.
FAR = float(2 ** 20)
# Largest integer a float32 holds exactly with all its neighbours: label keys must stay below it.
EXACT_FLOAT = float(2 ** 24)


def as_bool(m: torch.Tensor) -> torch.Tensor:
    """A mask as bool: bool kept, floats crack where > 0.5."""
    return m if m.dtype == torch.bool else m > 0.5


def shift_fill(x: torch.Tensor, step: int, dim: int, fill: float) -> torch.Tensor:
    """``x`` moved by ``step`` along ``dim`` (positive: y[p] = x[p - step]); ``fill`` enters.

    One constant pad with a negative pad on the far side, which crops: an exported graph holds
    one ``Pad`` (TensorRT's importer makes it a fill-mode slice) and no tensor-sized constants.
    """
    dim = dim % x.dim()
    n = x.shape[dim]
    step = max(-n, min(n, step))
    if step == 0:
        return x
    pad = [0, 0] * (x.dim() - dim)
    # F.pad lists (left, right) pairs from the last dim backwards.
    j = 2 * (x.dim() - 1 - dim)
    pad[j], pad[j + 1] = step, -step
    return F.pad(x, pad, value=fill)


def positions(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``0 .. L-1`` along ``dim`` of ``x``, shaped to broadcast against it."""
    dim = dim % x.dim()
    shape = [1] * x.dim()
    shape[dim] = x.shape[dim]
    return torch.arange(x.shape[dim], device=x.device).float().reshape(shape)


def nearest_background(fg: torch.Tensor, dim: int, sign: int, none: float, reach: int | None = None) -> torch.Tensor:
    """Index along ``dim`` of the nearest background pixel at or before (``sign=1``) or at or after
    (``sign=-1``) each pixel; ``none`` where there is none, or (with ``reach``) where there is
    none within ``reach`` pixels (the doubling then stops once it has seen that far).

    A prefix maximum (minimum) of the background indices by doubling: two ops a step, where
    counting the run itself (``a + (a == step) * shifted``) takes five.
    """
    pos = positions(fg, dim)
    bg = (~fg).float()
    # background: its own index; foreground: ``none``, which every background index beats
    x = bg * (pos - none) + none
    pick = torch.maximum if sign > 0 else torch.minimum
    step = 1
    # before the step s the scan has seen s - 1 pixels back
    while step < fg.shape[dim] and (reach is None or step - 1 < reach):
        x = pick(x, shift_fill(x, sign * step, dim, none))
        step *= 2
    return x


def prefix_sum(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Inclusive prefix sum along ``dim`` by doubling (log2 of the length in ``Pad`` + ``Add``
    steps): exact on integer-valued floats below ``2**24``, and no ``CumSum``, which TensorRT
    8.x imports as a loop with one step per element."""
    step = 1
    while step < x.shape[dim]:
        x = x + shift_fill(x, step, dim, 0.0)
        step *= 2
    return x


def run_lengths_dir(fg: torch.Tensor, dim: int, sign: int) -> torch.Tensor:
    """Length of the foreground run that ends at each pixel, looking back along ``sign * dim``
    (pixels outside the map are background; 0 on background)."""
    pos = positions(fg, dim)
    if sign > 0:
        return pos - nearest_background(fg, dim, 1, -1.0)
    return nearest_background(fg, dim, -1, float(fg.shape[dim])) - pos


def run_lengths(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For ``(..., L)`` 0/1 floats: lengths of the run ending at / starting at each position."""
    fg = v > 0.5
    return run_lengths_dir(fg, -1, 1), run_lengths_dir(fg, -1, -1)


def pow2_above(n: int) -> float:
    """The smallest power of two above ``n``, as a float."""
    return float(2 ** int(n).bit_length())


__all__ = ["as_bool", "FAR", "EXACT_FLOAT", "shift_fill", "positions", "nearest_background", "prefix_sum",
           "run_lengths_dir", "run_lengths", "pow2_above"]
