"""The round of CMRM's connected-component labelling, written once, and the ONNX ``Loop`` that repeats it.

:func:`label_rounds` returns two functions compiled from one generated source for a ``(B, h, w)``
map size:

* ``one_round`` (plain Python): one round of
  :func:`~crackess.refine.components.connected_components`. Eager code calls it round by round
  (running only the maps that still change).
* ``rounds`` (TorchScript, with the same ``one_round``): ``one_round`` repeated until it changes nothing or ``max_rounds`` have run. Traced
  export cannot express a loop whose length depends on the data; a scripted function called
  from the trace becomes one ONNX ``Loop`` with that stopping condition, so a graph pays for the
  rounds its maps need (up to about 11 on real cracks, most 0-4) instead of a fixed worst case.
  Exported graphs only: eager code never needs it.

The source is generated because every prefix-doubling step is unrolled for the map size (each
step a ``Pad`` of a fixed amount). Eager labels and graph labels therefore come from the same
arithmetic; ``tests/refine/test_cmrm_onnx.py`` compares the two.
"""

from __future__ import annotations

import contextlib
import contextvars
from functools import lru_cache
from typing import Any

import torch

from ..graph import is_dynamo_tracing, torchscript_unit
from ._scan import EXACT_FLOAT, pow2_above

_UNROLLED_ROUNDS: contextvars.ContextVar[bool] = contextvars.ContextVar("crackess_unrolled_cc_rounds", default=False)


@contextlib.contextmanager
def unrolled_cc_rounds(enabled: bool = True):
    """While active, exported graphs run every one of their connected-component rounds as
    plain ops (``iterations`` copies of the round) instead of one ONNX ``Loop`` that stops
    as soon as a round changes nothing, and compare every row of the erosion's kernel bank
    instead of looping over the rows of the batch's largest kernel; and CMRM's steps run on
    every map, not on the data-dependent batch of maps that hold foreground. For runtimes
    without ``Loop`` and for static graphs."""
    token = _UNROLLED_ROUNDS.set(bool(enabled))
    try:
        yield
    finally:
        _UNROLLED_ROUNDS.reset(token)


def rounds_unrolled() -> bool:
    """True inside :func:`unrolled_cc_rounds`."""
    return _UNROLLED_ROUNDS.get()


def _round_source(hb: int, wb: int, w: int, n: int, offsets: bool) -> list[str]:
    """``one_round(lab, bg, b0, e0, b1, e1, d0, d1, d2, d3)`` for ``(B, hb, wb)`` block maps of
    ``(B, H, W)`` pixel maps (``n = H * W`` pixels, ``w = W``).

    Each block is 2 x 2 pixels; labels are pixel linear indices. Per axis (block rows, then block
    columns) the minimum label spreads along whole linked runs of blocks by a forward prefix
    minimum, and one gather at each block's run end (``e0``/``e1``, linear block indices) gives
    every block of the run the run's minimum. The run term (``b0``/``b1``) is either an offset per
    run that keeps runs apart, so a plain prefix minimum of ``label + offset`` along the whole
    line is the prefix minimum of each run (``offsets``, two ops a doubling step), or, for maps
    too large for those keys to stay exact in float32, ``-scale * run length``, which gates a
    masked minimum (``scale`` a power of two above every label: ``barrier + scale * (step + 1)``
    is ``<= 0`` exactly when the run is longer than ``step`` and ``>= scale`` otherwise). Then
    the diagonal links, each direction a shifted minimum plus a penalty (``d0``..``d3``: 0 where
    the link exists, ``n`` where it does not), and one pointer jump (a label is a pixel index;
    the jump reads the label of that pixel's block). Background (``bg = n``) is restored with a
    maximum: masks enter as arithmetic rather than ``Where``, exact on these integer labels and
    several times cheaper in ONNX Runtime.
    """
    nb = hb * wb
    big = float(n)
    scale = pow2_above(n)
    lines = [
        "def one_round(lab: Tensor, bg: Tensor, b0: Tensor, e0: Tensor, b1: Tensor, e1: Tensor,",
        "              d0: Tensor, d1: Tensor, d2: Tensor, d3: Tensor) -> Tensor:",
        "    m = lab",
    ]
    for r, dim in enumerate((1, 2)):
        length = hb if dim == 1 else wb
        if offsets:
            lines.append(f"    m = m + b{r}")
        step = 1
        while step < length:
            pad = [0, 0, step, -step] if dim == 1 else [step, -step]
            if offsets:
                lines.append(f"    m = torch.minimum(m, torch.nn.functional.pad(m, {pad}, value={EXACT_FLOAT!r}))")
            else:
                lines.append(f"    m = torch.minimum(m, torch.maximum(torch.nn.functional.pad(m, {pad}, "
                             f"value={big!r}), b{r} + {scale * (step + 1)!r}))")
            step *= 2
        lines.append(f"    m = torch.gather(m.reshape(-1, {nb}), 1, e{r}).reshape(-1, {hb}, {wb})")
        if offsets:
            lines.append(f"    m = m - b{r}")
    # from the upper-left, lower-right, upper-right and lower-left neighbour (F.pad: left, right, top, bottom)
    for d, pad in enumerate(([1, -1, 1, -1], [-1, 1, -1, 1], [-1, 1, 1, -1], [1, -1, -1, 1])):
        if hb > 1 and wb > 1:
            lines.append(f"    m = torch.minimum(m, torch.nn.functional.pad(m, {pad}, value={big!r}) + d{d})")
    lines += [
        "    m = torch.maximum(m, bg)",
        # background points anywhere valid; its result is reset to n by the maximum below
        f"    ptr = torch.clamp(m, max={big - 1!r})",
        # the block of pixel p = y * W + x is (y // 2) * wb + x // 2; float floors are exact here
        # (integers below 2**24), and an integer floor division would export with Where
        f"    x = ptr - torch.floor(ptr / {float(w)!r}) * {float(w)!r}",
        f"    blk = torch.floor(ptr / {float(2 * w)!r}) * {float(wb)!r} + torch.floor(x / 2.0)",
        f"    jumped = torch.gather(m.reshape(-1, {nb}), 1, blk.reshape(-1, {nb}).long()).reshape(-1, {hb}, {wb})",
        "    return torch.maximum(torch.minimum(m, jumped), bg)",
    ]
    return lines


_LOOP_SOURCE = [
    "def rounds(lab: Tensor, bg: Tensor, b0: Tensor, e0: Tensor, b1: Tensor, e1: Tensor,",
    "           d0: Tensor, d1: Tensor, d2: Tensor, d3: Tensor, max_rounds: int) -> Tensor:",
    # the round count is a tensor, and the condition one tensor expression: a Python `and`
    # in the loop condition would export as an ONNX If
    "    rounds_run = torch.zeros([1])",
    "    limit = float(max_rounds)",
    # a map without foreground is already labelled
    "    active = (bg.amin(2).amin(1) < 0.5).float()",
    "    changing = bool((active.amax() > 0.5) & torch.all(rounds_run < limit))",
    "    while changing:",
    # only the maps the last round changed: a map a round leaves unchanged is at a fixed point
    "        idx = torch.nonzero(active > 0.5).reshape(-1)",
    "        old = lab.index_select(0, idx)",
    "        new = one_round(old, bg.index_select(0, idx), b0.index_select(0, idx), e0.index_select(0, idx),",
    "                        b1.index_select(0, idx), e1.index_select(0, idx), d0.index_select(0, idx),",
    "                        d1.index_select(0, idx), d2.index_select(0, idx), d3.index_select(0, idx))",
    # labels never grow, so "this map changed" is a float maximum (no int64 cast and sum)
    "        moved = ((old - new).amax(2).amax(1) > 0.0).float()",
    # back into the whole batch without a scatter: each map's row among the active ones
    "        slot = (torch.cumsum(active, 0) - 1.0).clamp(min=0.0).long()",
    "        keep = active.reshape(-1, 1, 1)",
    # exact: integer-valued floats times 0 or 1
    "        lab = lab + (new.index_select(0, slot) - lab) * keep",
    "        active = active * moved.index_select(0, slot)",
    "        rounds_run = rounds_run + 1.0",
    "        changing = bool((active.amax() > 0.5) & torch.all(rounds_run < limit))",
    "    return lab",
]


@lru_cache(maxsize=None)
def label_rounds(h: int, w: int, offsets: bool) -> tuple[Any, Any]:
    """``(one_round, rounds)`` for ``(B, h, w)`` pixel maps, compiled once per size (see the module
    docstring). They work on the ``(B, hb, wb)`` map of 2 x 2 blocks, ``hb = ceil(h / 2)``,
    ``wb = ceil(w / 2)``.

    ``one_round(lab, bg, b0, e0, b1, e1, d0, d1, d2, d3) -> lab`` and
    ``rounds(lab, bg, b0, e0, b1, e1, d0, d1, d2, d3, max_rounds) -> lab``: ``lab``, ``bg``,
    ``b0``/``b1`` (the run terms per axis) and ``d0``..``d3`` (the diagonal link penalties) are
    ``(B, hb, wb)`` floats, ``e0``/``e1`` the ``(B, hb * wb)`` int64 run ends.

    ``rounds`` is the TorchScript function under the TorchScript exporter and a
    ``torch._higher_order_ops.while_loop`` under ``torch.export`` (:func:`loop_rounds`); the
    TorchScript unit is compiled only when a TorchScript export first needs it, so eager code
    never touches TorchScript (deprecated from torch 2.16).

    Give ``rounds`` a ``lab`` tensor used nowhere else: the ONNX exporter lets a value carried
    into a ``Loop`` stand for the Loop's result at its other uses too.
    """
    hb, wb = -(-h // 2), -(-w // 2)
    round_src = "\n".join(_round_source(hb, wb, w, h * w, offsets)) + "\n"
    # The same text twice: run by Python for eager code (TorchScript's interpreter costs about 10 %
    # there), compiled by TorchScript with the loop for export.
    namespace: dict[str, Any] = {"torch": torch, "Tensor": torch.Tensor}
    exec(compile(round_src, f"<crackess label round {h}x{w}>", "exec"), namespace)
    one_round = namespace["one_round"]

    def rounds(*args: Any) -> torch.Tensor:
        if is_dynamo_tracing():
            return loop_rounds(one_round, *args)
        return _scripted(round_src)(*args)

    return one_round, rounds


@lru_cache(maxsize=None)
def _scripted(round_src: str) -> Any:
    return torchscript_unit(round_src + "\n".join(_LOOP_SOURCE) + "\n").rounds


def loop_rounds(one_round: Any, lab: torch.Tensor, bg: torch.Tensor, *extra: Any) -> torch.Tensor:
    """``one_round`` repeated until no map changes or ``max_rounds`` (the last argument) have run,
    as one ``while_loop`` (``torch.export``; an ONNX ``Loop`` in the dynamo exporter's graph).

    Unlike the TorchScript loop, every round runs on every map: a map at its fixed point stays
    there (a round of it changes nothing), so the labels are the same, and the loop body keeps
    the static shapes ``while_loop`` asks for.
    """
    from torch._higher_order_ops.while_loop import while_loop  # a private module: loaded only by graphs that need it

    *maps, max_rounds = extra
    # an int, not a float: torch 2.16 refuses a float captured by a loop body (a SymFloat input)
    limit = int(max_rounds)
    # a map without foreground is labelled already
    active = (bg.amin(2).amin(1) < 0.5).any()

    def cond(i: torch.Tensor, changed: torch.Tensor, cur: torch.Tensor) -> torch.Tensor:
        return changed & (i < limit)

    def body(i: torch.Tensor, changed: torch.Tensor, cur: torch.Tensor):
        new = one_round(cur, bg, *maps)
        return i + 1.0, (new != cur).any(), new

    start = torch.zeros((), dtype=torch.float32, device=lab.device)
    _, _, out = while_loop(cond, body, (start, active.clone(), lab.clone()))
    return out


__all__ = ["unrolled_cc_rounds", "rounds_unrolled", "label_rounds", "loop_rounds"]
