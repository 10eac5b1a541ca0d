"""Input validation shared by the public entry points.

Every check raises a typed :mod:`crackess.errors` exception whose message
names the argument and what was wrong with it.
"""

from __future__ import annotations

import numpy as np

from .data.io import MAX_PIXELS, float_image_to_uint8
from .errors import ImageError, InputError, PromptError

ALLOWED_POINT_LABELS = (-1, 0, 1)
POINT_VARIANTS = (0, 2, 4, 6)   # CMRM's point counts: the paper's 2/4/6, and 0 for no refinement
MASK_THRESHOLD_LIMIT = 20.0  # a logit beyond this is a probability of 0 or 1 in fp32 terms


def check_point_variant(points, name: str = "points") -> int:
    """The CMRM variant: 0 (no refinement), 2, 4 or 6 points per map."""
    if isinstance(points, bool) or points not in POINT_VARIANTS:
        raise InputError(f"{name} must be 0, 2, 4 or 6, got {points!r}")
    return int(points)


def check_device(device, name: str = "device"):
    """``cpu``, ``cuda`` or ``cuda:N`` (a string or a ``torch.device``) as a ``torch.device``; an
    unknown name or a CUDA device this torch build cannot see is refused before any work starts."""
    import torch  # torch only for tensor inputs: the CLI and the ONNX Runtime runner use these checks without it

    if isinstance(device, torch.device):
        dev = device
    else:
        try:
            dev = torch.device(device)
        except (RuntimeError, TypeError, ValueError) as exc:
            raise InputError(f"{name} must be cpu, cuda or cuda:N, got {device!r}") from exc
    if dev.type not in ("cpu", "cuda"):
        raise InputError(f"{name} must be cpu, cuda or cuda:N, got {device!r}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"{name} {str(device)!r} was asked for, but this torch build sees no CUDA device")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise InputError(f"{name} {str(device)!r}: only {torch.cuda.device_count()} CUDA device(s) visible")
    return dev


def check_mask_threshold(value, name: str = "mask_threshold") -> float:
    """A mask threshold as a float logit in ``(-20, 20)``; :class:`InputError` naming ``name`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not -MASK_THRESHOLD_LIMIT < float(value) < MASK_THRESHOLD_LIMIT:
        raise InputError(f"{name} must be a logit in (-20, 20), got {value!r}")
    return float(value)


def check_rgb_image(image, name: str = "image", allow_float: bool = True) -> np.ndarray:
    """Validate an ``HxWx3`` RGB image and return it as a C-contiguous uint8 array.

    The strict check of the model-level APIs (the predictor, the letterbox); the pipeline's
    lenient :func:`crackess.data.io.as_rgb_uint8` also converts grayscale, RGBA and 16-bit.
    Accepted: ``uint8``, or (``allow_float``) a float array on the **0..255** scale with finite
    values. Floats within [0, 1] (and not all zero) are refused, because
    feeding them as 0..255 would silently give a black image.
    Other dtypes (uint16, int, bool) are refused with a hint; convert with
    :func:`crackess.data.io.as_rgb_uint8` first.
    """
    if hasattr(image, "detach") and hasattr(image, "numpy"):
        raise ImageError(f"{name} must be a numpy HxWx3 array here, got a torch tensor; use .cpu().numpy()")
    if not isinstance(image, np.ndarray):
        raise ImageError(f"{name} must be a numpy array of shape HxWx3, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3:
        hint = ""
        if image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 2, 4)):
            hint = " (grayscale and RGBA images must be converted to RGB; see crackess.data.io.as_rgb_uint8)"
        elif image.ndim == 3 and image.shape[0] == 3:
            hint = " (looks channel-first; pass HxWx3)"
        raise ImageError(f"{name} must have shape HxWx3 (RGB), got {tuple(image.shape)}{hint}")
    h, w = image.shape[:2]
    if h < 1 or w < 1:
        raise ImageError(f"{name} is empty: shape {tuple(image.shape)}")
    if h * w > MAX_PIXELS:
        raise ImageError(f"{name} has {h} x {w} = {h * w / 1e6:.0f} MP, above the cap of {MAX_PIXELS / 1e6:.0f} MP "
                         "(crackess.data.io.MAX_PIXELS)")
    if image.dtype == np.uint8:
        return np.ascontiguousarray(image)
    if allow_float and np.issubdtype(image.dtype, np.floating):

        return np.ascontiguousarray(float_image_to_uint8(image, name))
    raise ImageError(
        f"{name} must be uint8 (or float on the 0..255 scale), got dtype {image.dtype}; "
        "convert 16-bit or integer images with crackess.data.io.as_rgb_uint8"
    )


def as_float_array(x, name: str) -> np.ndarray:
    """``x`` as a float64 array, or :class:`PromptError`: complex values are refused (a cast would
    drop their imaginary part without a word), as are strings and ragged lists."""
    try:
        raw = np.asarray(x)
    except (TypeError, ValueError) as exc:
        raise PromptError(f"{name} must be a numeric array, got {type(x).__name__}: {exc}") from None
    if raw.dtype.kind == "c":
        raise PromptError(f"{name} must hold real numbers, got complex values ({raw.dtype})")
    if raw.dtype.kind in "SUV":
        raise PromptError(f"{name} must be numeric, got {raw.dtype} values")
    try:
        return np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PromptError(f"{name} must be numeric, got {type(x).__name__}: {exc}") from None



def check_boxes(boxes, image_hw: tuple[int, int], name: str = "boxes") -> np.ndarray:
    """Validate XYXY boxes in original-image pixels; return ``(K, 4)`` float64, clipped.

    A box that extends past the image is clipped to ``[0, W] x [0, H]``. A box
    with NaN/Inf, inverted corners (x2 < x1 or y2 < y1), or nothing left
    inside the image after clipping raises :class:`~crackess.PromptError`.
    A single box of shape ``(4,)`` is accepted as ``(1, 4)``.
    """
    arr = as_float_array(boxes, name)
    if arr.ndim == 1 and arr.shape[0] == 4:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise PromptError(f"{name} must have shape (K, 4) as x1, y1, x2, y2, got {tuple(arr.shape)}")
    if arr.shape[0] == 0:
        raise PromptError(f"{name} is empty: give at least one box")
    if not np.isfinite(arr).all():
        bad = np.where(~np.isfinite(arr).all(1))[0]
        raise PromptError(f"{name} has NaN or Inf in box(es) {bad[:8].tolist()}")
    inverted = (arr[:, 2] < arr[:, 0]) | (arr[:, 3] < arr[:, 1])
    if inverted.any():
        idx = np.where(inverted)[0]
        raise PromptError(f"{name}: box(es) {idx[:8].tolist()} have x2 < x1 or y2 < y1 (expected x1, y1, x2, y2)")
    h, w = image_hw
    out = arr.copy()
    out[:, [0, 2]] = out[:, [0, 2]].clip(0, w)
    out[:, [1, 3]] = out[:, [1, 3]].clip(0, h)
    empty = (out[:, 2] <= out[:, 0]) | (out[:, 3] <= out[:, 1])
    outside = empty & ~((arr[:, 2] == arr[:, 0]) | (arr[:, 3] == arr[:, 1]))
    if outside.any():
        idx = np.where(outside)[0]
        raise PromptError(f"{name}: box(es) {idx[:8].tolist()} lie entirely outside the {w}x{h} image")
    return out


def check_points(coords, labels, image_hw: tuple[int, int] | None = None,
                 name: str = "point_coords") -> tuple[np.ndarray, np.ndarray]:
    """Validate ``(..., N, 2)`` point coordinates and ``(..., N)`` labels.

    Labels must be 1 (positive), 0 (negative) or -1 (padding). Coordinates
    of non-padding points must be finite and, when ``image_hw`` is given,
    inside ``[0, W] x [0, H]``.
    """
    if coords is None or labels is None:
        raise PromptError("point_coords and point_labels must be given together")
    c = as_float_array(coords, name)
    lab = as_float_array(labels, "point_labels")
    if c.ndim < 2 or c.shape[-1] != 2:
        raise PromptError(f"{name} must have shape (N, 2) as x, y, got {tuple(c.shape)}")
    if lab.shape != c.shape[:-1]:
        raise PromptError(f"point_labels shape {tuple(lab.shape)} does not match {name} shape {tuple(c.shape)}")
    if c.shape[-2] == 0:
        raise PromptError(f"{name} is empty: give at least one point")
    if not np.isfinite(lab).all() or not np.isin(lab, ALLOWED_POINT_LABELS).all():
        bad = np.unique(lab[~np.isin(lab, ALLOWED_POINT_LABELS)])
        raise PromptError(f"point_labels must be 1 (positive), 0 (negative) or -1 (padding), got {bad[:8].tolist()}")
    real = lab != -1
    if not np.isfinite(c[real]).all():
        raise PromptError(f"{name} has NaN or Inf coordinates")
    if image_hw is not None:
        h, w = image_hw
        cr = c[real]
        out = (cr[:, 0] < 0) | (cr[:, 0] > w) | (cr[:, 1] < 0) | (cr[:, 1] > h)
        if out.any():
            raise PromptError(f"{name}: {int(out.sum())} point(s) lie outside the {w}x{h} image, e.g. {cr[out][0].tolist()}")
    c = np.where(real[..., None], c, 0.0)
    return c, lab.astype(np.int64)
