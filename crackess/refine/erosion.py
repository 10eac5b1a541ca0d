"""CMRM step 2: erode the difference and intersection maps by an elliptical kernel.

Two forms of the same step: :func:`erode_ellipse_cv` (OpenCV, one ``(H, W)`` map; the reference
and the OpenCV engine) and :func:`erode_ellipse` (tensor, a batch of ``(B, 1, H, W)`` maps with one
kernel size each; the tensor engine and exported graphs). They are equal pixel for pixel
(``tests/refine/test_cmrm_steps.py``). :func:`erode_for_kernel` turns the kernel choice, hard
indices or soft weights over :data:`KERNEL_SIZES`, into eroded maps.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InputError
from ._scan import FAR, as_bool, nearest_background, positions, shift_fill
from .rounds import rounds_unrolled
from ..graph import is_dynamo_tracing, is_exporting, torchscript_unit

KERNEL_SIZES = tuple(range(3, 32, 2))  # the 15 odd sizes 3..31 (Eq. 6 with n = 15)


def ellipse_kernel(size: int) -> np.ndarray:
    """OpenCV's elliptical structuring element, ``(size, size)`` uint8 0/1."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (int(size), int(size)))


@lru_cache(maxsize=None)
def _kernel(size: int) -> np.ndarray:
    # built once per size: the OpenCV engine erodes every crop of every frame
    return ellipse_kernel(size)


def erode_ellipse_cv(mask: np.ndarray, size: int) -> np.ndarray:
    """Erode an ``(H, W)`` 0/1 map (uint8 result); pixels outside the image never erode (OpenCV's default border)."""
    return cv2.erode(np.asarray(mask, dtype=np.uint8), _kernel(int(size)))


@lru_cache(maxsize=None)
def ellipse_half_widths(size: int) -> tuple[int, ...]:
    """Half-width of each row of OpenCV's ``size x size`` ellipse, from the centre row outwards.

    Row ``c + r`` spans columns ``c - w(r) .. c + w(r)``; the kernel is checked
    to be symmetric and row-convex, so erosion can be written per row.
    """
    k = ellipse_kernel(size).astype(bool)
    c = size // 2
    widths = []
    for r in range(c + 1):
        cols = np.flatnonzero(k[c + r])
        w = int(cols.max() - c) if cols.size else -1
        row = np.zeros(size, bool)
        if w >= 0:
            row[c - w:c + w + 1] = True
        if not (np.array_equal(k[c + r], row) and np.array_equal(k[c - r], row)):  # pragma: no cover
            raise RuntimeError(f"ellipse kernel {size} is not symmetric and row-convex")
        widths.append(w)
    return tuple(widths)


def horizontal_radius(fg: torch.Tensor, reach: int | None = None) -> torch.Tensor:
    """For ``(B, H, W)`` 0/1 maps: the largest ``w`` with ``[x - w, x + w]`` all foreground, -1 on background.

    Pixels outside the image count as foreground, so the border never erodes
    (OpenCV's default border for erosion): the radius is the distance to the nearest
    background pixel on either side, minus one, and a side without one is at least
    ``FAR`` away (so rows without background get at least ``FAR - 1``, whatever the width).
    With ``reach``, only radii up to ``reach`` are exact; larger ones are at least ``reach``
    (the scans stop looking farther than ``reach + 1`` pixels).
    """
    fg = as_bool(fg)
    width = fg.shape[-1]
    pos = positions(fg, -1)
    far = None if reach is None else int(reach) + 1
    left = pos - nearest_background(fg, -1, 1, -FAR, far)
    right = nearest_background(fg, -1, -1, FAR + width, far) - pos
    return torch.minimum(left, right) - 1


@lru_cache(maxsize=None)
def _row_thresholds(max_size: int) -> np.ndarray:
    """``[size, c_max + r]`` = half-width the run at row offset ``r`` must reach; -1 = no row there."""
    c_max = max_size // 2
    table = np.full((max_size + 1, 2 * c_max + 1), -1.0, np.float32)
    for k in range(1, max_size + 1, 2):
        for r, w in enumerate(ellipse_half_widths(k)):
            table[k, c_max + r] = table[k, c_max - r] = float(w)
    return table


def erode_ellipse(fg: torch.Tensor, size: torch.Tensor | int, max_size: int = max(KERNEL_SIZES)) -> torch.Tensor:
    """Binary erosion of ``(B, 1, H, W)`` maps by OpenCV's elliptical kernel, one size per map.

    ``size`` is an int or a ``(B,)`` tensor of odd sizes. A pixel survives when
    every kernel row ``r`` finds a long enough horizontal foreground run at
    row ``y + r``: ``radius(y + r, x) >= w(|r|)``. That is one comparison per
    kernel row, whatever the kernel size, and equals ``cv2.erode`` exactly.
    """
    if fg.dim() != 4 or fg.shape[1] != 1:
        raise InputError(f"erode_ellipse expects (B, 1, H, W), got {tuple(fg.shape)}")
    bsz = fg.shape[0]
    c_max = max_size // 2
    rad = horizontal_radius(fg[:, 0] > 0.5, reach=c_max)      # no kernel row is wider than c_max
    if isinstance(size, int):
        size = torch.full((bsz,), size, dtype=torch.long, device=fg.device)
    if not (size.dim() == 1 and size.shape[0] == bsz):
        raise InputError(f"size must be an int or a ({bsz},) tensor, got shape {tuple(size.shape)}")
    if not is_exporting() and ((size < 1) | (size > max_size) | (size % 2 == 0)).any():
        raise InputError(f"kernel sizes must be odd and in 1..{max_size}, got {size.tolist()}")
    table = torch.from_numpy(_row_thresholds(max_size))
    thr = table.to(fg.device)[size.long().to(fg.device)]  # (B, 2c+1); -1 = no constraint at that row
    out = fg[:, 0] > 0.5
    if is_exporting() and not rounds_unrolled():
        # One ONNX Loop over the row offsets the batch's largest kernel has: a graph holds the whole
        # bank (up to 31 rows), while a frame's kernels are mostly the smallest (3 rows).
        reach = torch.div(size.max(), 2, rounding_mode="floor")
        out = out & (rad >= thr[:, c_max].reshape(bsz, 1, 1))
        rows = _rows_while_loop if is_dynamo_tracing() else _rows_loop()
        return rows(rad, out, thr, reach, c_max)[:, None]
    for j in range(2 * c_max + 1):
        r = j - c_max
        # rows outside the image: foreground, as far from background as a row can be
        shifted = shift_fill(rad, -r, 1, FAR) if r else rad  # radius at row y + r
        out = out & (shifted >= thr[:, j].reshape(bsz, 1, 1))
    return out[:, None]


# Each round moves both radius maps one row (a Pad of fixed amount, as TensorRT wants) and reads the
# two kernel rows' thresholds; a round past the last row (ONNX-TensorRT's Loop import is reported to
# run one more) re-reads the outermost rows, which changes nothing.
_ROWS_SOURCE = f"""
def erode_rows(rad: Tensor, out: Tensor, thr: Tensor, reach: Tensor, c_max: int) -> Tensor:
    below = rad
    above = rad
    for i in range(int(reach)):
        r = i + 1
        below = torch.nn.functional.pad(below, [0, 0, -1, 1], value={FAR!r})
        above = torch.nn.functional.pad(above, [0, 0, 1, -1], value={FAR!r})
        t_below = thr.select(1, min(c_max + r, 2 * c_max)).reshape(-1, 1, 1)
        t_above = thr.select(1, max(c_max - r, 0)).reshape(-1, 1, 1)
        out = out & (below >= t_below) & (above >= t_above)
    return out
"""


@lru_cache(maxsize=None)
def _rows_loop():
    """The kernel rows of :func:`erode_ellipse` as a TorchScript loop over row offsets
    ``1 .. reach``, ``reach`` the largest half-size of the batch's kernels: ``rad`` is the
    ``(B, H, W)`` radius map, ``out`` the centre row's result, ``thr`` the ``(B, 2 c + 1)``
    thresholds. Exported graphs only (a data-dependent trip count becomes one ONNX ``Loop``)."""
    return torchscript_unit(_ROWS_SOURCE).erode_rows


def _rows_while_loop(rad: torch.Tensor, out: torch.Tensor, thr: torch.Tensor, reach: torch.Tensor,
                     c_max: int) -> torch.Tensor:
    """:func:`_rows_loop`'s rounds as a ``while_loop`` (``torch.export``; an ONNX ``Loop``): the same
    row offsets ``1 .. reach``, the same pads and thresholds."""
    from torch._higher_order_ops.while_loop import while_loop  # a private module: loaded only by graphs that need it

    # (B, 2c+1) -> (2c+1, B, 1, 1): the threshold of row offset r is a dynamic index into the rows
    rows = thr.transpose(0, 1)[:, :, None, None]

    def cond(i, below, above, acc):
        return i < reach

    def body(i, below, above, acc):
        r = i + 1
        below = F.pad(below, [0, 0, -1, 1], value=FAR)
        above = F.pad(above, [0, 0, 1, -1], value=FAR)
        t_below = rows.index_select(0, (c_max + r).clamp(max=2 * c_max).reshape(1))[0]
        t_above = rows.index_select(0, (c_max - r).clamp(min=0).reshape(1))[0]
        return r, below, above, acc & (below >= t_below) & (above >= t_above)

    start = torch.zeros((), dtype=reach.dtype, device=rad.device)
    _, _, _, res = while_loop(cond, body, (start, rad.clone(), rad.clone(), out.clone()))
    return res


def erode_bank(fg: torch.Tensor, sizes: tuple[int, ...] = KERNEL_SIZES) -> torch.Tensor:
    """Erode ``(B, 1, H, W)`` binary maps by every size in ``sizes`` -> ``(B, K, H, W)`` bool."""
    bsz, k = fg.shape[0], len(sizes)
    rep = fg[None].expand(k, *fg.shape).reshape(k * bsz, *fg.shape[1:])
    size = torch.tensor(sizes, device=fg.device)[:, None].expand(k, bsz).reshape(-1)
    return erode_ellipse(rep, size, max_size=max(sizes)).reshape(k, bsz, *fg.shape[-2:]).transpose(0, 1)


def check_kernel_indices(kernel: torch.Tensor, crops: int, sizes: tuple[int, ...] = KERNEL_SIZES) -> None:
    """A typed error unless ``kernel`` holds ``crops`` indices into ``sizes`` (values are checked in
    eager code only: a graph cannot raise)."""
    if kernel.dim() != 1 or kernel.shape[0] != crops:
        raise InputError(f"kernel has {tuple(kernel.shape)} entries for {crops} crops")
    if not is_exporting() and ((kernel < 0) | (kernel >= len(sizes))).any():
        raise InputError(f"kernel indices must lie in 0..{len(sizes) - 1}, got {kernel.tolist()}")


def erode_for_kernel(maps: torch.Tensor, kernel: torch.Tensor, sizes: tuple[int, ...] = KERNEL_SIZES,
                     repeat: int = 1) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Erode ``(R * B, 1, H, W)`` maps by the kernel chosen for each of the ``B`` crops.

    ``kernel`` is ``(B,)`` integer indices into ``sizes`` (hard selection) or ``(B, K)`` weights over
    the bank that sum to 1 (soft selection of training: the maps are eroded by every size and
    averaged with the weights; the 0.5 level set of the arg-max size drives the hard steps).
    The ``R = repeat`` stacked map sets (CMRM's difference and intersection) share each crop's kernel.

    Returns ``(eroded (R*B, H, W) bool, soft (R*B, H, W) float or None)``.
    """
    bsz = maps.shape[0] // repeat
    if kernel.dim() == 1:
        check_kernel_indices(kernel, bsz, sizes)
        size = torch.tensor(sizes, device=maps.device)[kernel.long().clamp(0, len(sizes) - 1)]
        # Eager code only compares the rows the largest chosen kernel has; a graph keeps the whole bank.
        top = max(sizes) if is_exporting() else int(size.max())
        return erode_ellipse(maps, torch.cat([size] * repeat), max_size=top)[:, 0], None
    if kernel.dim() == 2 and kernel.shape == (bsz, len(sizes)):
        bank = erode_bank(maps, sizes).float()                            # (R*B, K, H, W)
        weights = torch.cat([kernel] * repeat, 0)
        soft = (bank * weights[:, :, None, None]).sum(1)
        hard_idx = weights.argmax(1)
        eroded = torch.gather(bank, 1, hard_idx[:, None, None, None].expand(-1, 1, *bank.shape[-2:]))[:, 0] > 0.5
        return eroded, soft
    raise InputError(f"kernel must be (B,) indices or (B, {len(sizes)}) weights, got {tuple(kernel.shape)}")


__all__ = ["KERNEL_SIZES", "check_kernel_indices", "ellipse_kernel", "erode_ellipse_cv", "ellipse_half_widths", "horizontal_radius",
           "erode_ellipse", "erode_bank", "erode_for_kernel"]
