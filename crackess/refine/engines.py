"""Which code extracts CMRM's points: the batched tensor code or OpenCV, one crop at a time.

Both compute the same thing (Algorithms 1 and 2 of the paper, with the
choices listed in :mod:`crackess.refine.reference`):

* ``"tensor"`` (:func:`~crackess.refine.cmrm.extract_prompts`): static shapes,
  no Python loop; the only form an exported graph can hold, and the fast one
  on a GPU. On a CPU its run-length and label-propagation passes cost tens of
  milliseconds per 256 px crop.
* ``"opencv"`` (:func:`extract_prompts_opencv`): the reference's OpenCV
  steps, one erosion per map and one contour search per batch.
  ``cv2.erode`` and ``cv2.findContours`` take well under a millisecond per
  crop on a CPU, so on a CPU this is the fast engine.
* ``"auto"``: OpenCV for hard kernel choices on a CPU tensor in eager mode,
  the tensor code everywhere else (CUDA, tracing and ONNX export, and the
  soft kernel selection of training, which needs differentiable centroids).

The two agree exactly on real masks (``tests/refine/test_engines.py``,
``crackess bench cmrm``). Where they can differ: the tensor code keeps at
most ``capacity`` components per map (it reports ``overflow``), and it
counts a component inside the hole of another, which OpenCV's external
contours skip.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from ..errors import InputError
from .cmrm import POINTS_PER_SET, CMRMPrompts
from .reference import DEFAULT_MIN_AREA, DEFAULT_SLICES, KERNEL_SIZES, erode_ellipse, select_points

ENGINES = ("auto", "tensor", "opencv")


def check_engine(engine) -> str:
    """``engine`` if it is one of :data:`ENGINES`, else a typed error that lists them."""
    if not isinstance(engine, str) or engine not in ENGINES:
        raise InputError(f"cmrm_engine must be one of {', '.join(repr(e) for e in ENGINES)}, got {engine!r}")
    return engine


def tracing() -> bool:
    """True while a graph is being traced or exported (only the tensor engine can be recorded)."""
    return bool(torch.jit.is_tracing() or torch.onnx.is_in_onnx_export())


def resolve_engine(engine: str, device: torch.device | str, soft: bool = False) -> str:
    """The engine that runs for a setting on ``device``: ``"tensor"`` or ``"opencv"``.

    A graph being traced always records the tensor engine, whatever the
    setting (an exported file cannot call OpenCV). The soft kernel selection
    of training needs the tensor engine too.
    """
    check_engine(engine)
    if tracing() or soft:
        return "tensor"
    if engine == "auto":
        return "opencv" if torch.device(device).type == "cpu" else "tensor"
    return engine


def _slice_centres(lines: np.ndarray) -> list[int | None]:
    """For each row of ``lines (S, L)`` (0/1), the middle one of its run centres, as
    :func:`~crackess.refine.reference.find_centers` and Algorithm 2 pick it (``None`` for an
    all-zero row): run edges of all slices of a contour at once."""
    s, n = lines.shape
    pad = np.zeros((s, n + 2), np.int8)
    pad[:, 1:-1] = lines
    rows, cols = np.nonzero(np.diff(pad, axis=1))       # row-major: each row's edges in order
    out: list[int | None] = [None] * s
    if rows.size == 0:
        return out
    bounds = np.searchsorted(rows, np.arange(s + 1))
    for i in range(s):
        e = cols[bounds[i]:bounds[i + 1]]
        if e.size:
            j = (e.size // 2) // 2                            # the middle run
            out[i] = int(e[2 * j] + (e[2 * j + 1] - e[2 * j]) // 2)   # run[len(run) // 2]
    return out


def _contour_points(eroded: np.ndarray, c: np.ndarray, y_off: int, min_area: float, n: int,
                    pts: list[tuple[int, int]]) -> None:
    """Algorithm 2 for one external contour ``c`` (its ``y`` shifted by ``y_off``) of ``eroded``."""
    if cv2.contourArea(c) <= min_area:
        return
    x, y, w, h = cv2.boundingRect(c)
    y -= y_off
    if w > h:
        at = [x + i * (w // n) for i in range(1, n)]
        for cx, cy in zip(at, _slice_centres(eroded[y:y + h, at].T)):
            if cy is not None:
                pts.append((cx, y + cy))
    else:
        at = [y + i * (h // n) for i in range(1, n)]
        for row, centre in zip(at, _slice_centres(eroded[at, x:x + w])):
            if centre is not None:
                pts.append((x + centre, row))


def candidates_batch(tall: np.ndarray, min_area: float = DEFAULT_MIN_AREA,
                     n: int = DEFAULT_SLICES) -> list[list[tuple[int, int]]]:
    """Lines 6-14 of Algorithm 1 (:func:`~crackess.refine.reference.candidate_points`) for every
    map of a batch stacked as ``tall (N, H + 1, W)`` uint8 0/1, the last row of each map 0.

    One ``cv2.findContours`` call covers the batch: the zero row between maps keeps every
    8-connected component and external contour inside its own map, and each contour goes back
    to its map by its rows. The order of a map's candidates may differ from the reference's;
    the deterministic point selection sorts them by linear index first, so the chosen points
    do not depend on it.
    """
    num, h1, w = tall.shape
    out: list[list[tuple[int, int]]] = [[] for _ in range(num)]
    if num == 0:
        return out
    contours, _ = cv2.findContours(tall.reshape(-1, w), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    for c in contours:
        j = int(c[0, 0, 1]) // h1
        _contour_points(tall[j], c, j * h1, min_area, n, out[j])
    return out


def extract_prompts_opencv(m: torch.Tensor, m2: torch.Tensor, kernel: torch.Tensor, points: int = 4, *,
                           sizes: tuple[int, ...] = KERNEL_SIZES, min_area: float = DEFAULT_MIN_AREA,
                           n: int = DEFAULT_SLICES, deterministic: bool = True,
                           generator: torch.Generator | None = None) -> CMRMPrompts:
    """CMRM's points with OpenCV, packed as :func:`~crackess.refine.cmrm.extract_prompts` packs them.

    The steps of :func:`~crackess.refine.reference.reference_cmrm_points`, with the same
    OpenCV calls, with less per-crop overhead: one contour search covers the batch
    (:func:`candidates_batch`), and the slice centres of a contour come from one pass over its
    slices' run edges. On a CPU it runs about as fast as the reference loop (``crackess bench
    cmrm``) and some hundred times faster than the tensor engine.

    Args:
        m, m2: ``(B, 1, H, W)`` masks ``M`` and ``M'`` (bool, or floats where > 0.5 is crack),
            mask-pixel frame; any device (they are copied to the CPU).
        kernel: ``(B,)`` integer indices into ``sizes``.
        points: 2, 4 or 6.
        deterministic: the first point of each map is the candidate with the smallest linear
            index (what the tensor engine does); otherwise a random one, drawn from a NumPy
            generator seeded from ``generator`` (the two engines then draw different points).

    Returns:
        :class:`CMRMPrompts` on the masks' device: ``points (B, P, 2)`` float ``(x, y)``,
        negatives first, ``labels (B, P)`` (-1 where a map gave no point), the eroded maps
        ``diff``/``inter (B, H, W)`` bool, and ``overflow (B, 2)`` zeros (no capacity limit).
    """
    if points not in POINTS_PER_SET:
        raise InputError(f"points must be 2, 4 or 6, got {points!r}")
    if m.dim() != 4 or m.shape[1] != 1 or m.shape != m2.shape:
        raise InputError(f"M and M' must both be (B, 1, H, W), got {tuple(m.shape)} and {tuple(m2.shape)}")
    bsz = m.shape[0]
    if kernel.dim() != 1 or kernel.shape[0] != bsz or kernel.is_floating_point():
        raise InputError(f"the OpenCV engine takes (B,) integer kernel indices, got {tuple(kernel.shape)} "
                         f"{kernel.dtype} for {bsz} crops")
    kidx = kernel.tolist()
    if any(not 0 <= k < len(sizes) for k in kidx):
        raise InputError(f"kernel indices must lie in 0..{len(sizes) - 1}, got {kidx}")
    per = POINTS_PER_SET[points]
    a = ((m > 0.5) if m.dtype != torch.bool else m)[:, 0]
    b = ((m2 > 0.5) if m2.dtype != torch.bool else m2)[:, 0]
    an, bn = a.cpu().numpy().view(np.uint8), b.cpu().numpy().view(np.uint8)
    h, w = an.shape[-2:]
    # diff then inter, eroded straight into the stacked image the contour search reads
    tall = np.zeros((2 * bsz, h + 1, w), np.uint8)
    for i in range(bsz):
        size = sizes[kidx[i]]
        tall[i, :h] = erode_ellipse(an[i] & (1 - bn[i]), size)
        tall[bsz + i, :h] = erode_ellipse(an[i] & bn[i], size)
    rng = None
    if not deterministic:
        rng = np.random.default_rng(int(torch.randint(0, 2 ** 62, (1,), generator=generator)))
    pts = np.zeros((bsz, 2 * per, 2), np.float32)
    labels = np.full((bsz, 2 * per), -1, np.int64)
    cands = candidates_batch(tall, min_area, n)
    for j in range(2 * bsz):
        chosen = select_points(cands[j], per, w, rng)
        if chosen:
            # a map with any candidate gives exactly `per` points (repeats when it has fewer)
            i, lab = j % bsz, j // bsz
            pts[i, lab * per:(lab + 1) * per] = chosen
            labels[i, lab * per:(lab + 1) * per] = lab
    dev = m.device
    labels_t = torch.from_numpy(labels).to(dev)
    eroded_t = torch.from_numpy(tall[:, :h].view(bool)).to(dev)
    return CMRMPrompts(points=torch.from_numpy(pts).to(dev), labels=labels_t, refine=(labels_t >= 0).any(1),
                       diff=eroded_t[:bsz], inter=eroded_t[bsz:],
                       overflow=torch.zeros(bsz, 2, dtype=torch.long, device=dev))


__all__ = ["ENGINES", "check_engine", "resolve_engine", "extract_prompts_opencv", "candidates_batch", "tracing"]
