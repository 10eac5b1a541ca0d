"""Reading and writing images and masks, and turning arrays into RGB uint8.

Every image that enters crackess goes through :func:`read_image` (files) or
:func:`as_rgb_uint8` (arrays), and every mask through :func:`read_mask` or
:func:`as_bool_mask`, so the conversion rules below hold everywhere.

Conversion rules (files and arrays alike)
-----------------------------------------
- **Grayscale** is copied into all three channels.
- **Alpha is dropped**: RGBA and LA keep their colour as stored, with no
  compositing. Crack photographs carry alpha only as an export artefact, and
  compositing would change the pixels a mask was drawn on.
- **16-bit** samples are scaled to 8 bits with ``round(v * 255 / 65535)``
  (so 0 -> 0, 65535 -> 255, no clipping of the top byte).
- **Palette** images are expanded through their palette (transparency
  dropped as above). CMYK, YCbCr, LAB and HSV files are converted to RGB by
  Pillow.
- **One image per file.** A file holding several pages or frames (a multi-page
  TIFF, an animated GIF, WebP or PNG) is refused, naming how many it holds:
  reading only the first would lose the others without a word.
- **EXIF orientation is not applied.** The pixels are returned as stored,
  because masks are aligned with the stored pixels, not with the rotated view.
- **Whole files only.** A truncated or corrupt file is refused, never read as
  far as it goes: a JPEG that ends early, and a PNG whose image data holds
  fewer rows than its header declares (Pillow fills the missing rows with
  black and reports no error, so crackess counts the rows itself:
  :func:`_png_rows_missing`).
- **Size limit**: a file whose header declares more than
  :data:`MAX_PIXELS` pixels is refused before any pixel is decoded
  (decompression bombs). 150 MP covers a stitched 15000x10000 panorama; a
  3500x2000 inspection frame is 7 MP.

Array rules (:func:`as_rgb_uint8`)
----------------------------------
- Shapes ``(H, W)``, ``(H, W, 1)``, ``(H, W, 2)`` (gray and alpha; alpha
  dropped), ``(H, W, 3)`` (taken as RGB: a BGR array cannot be told apart and
  stays BGR) and ``(H, W, 4)`` (alpha dropped).
  Channel-first ``(3, H, W)`` is refused with a hint, never guessed.
- **Byte order** never changes a value: a big-endian array is read as the
  same numbers in the machine's order first (``>u2`` is scaled like ``uint16``).
- ``uint8``: as is. ``bool``: False -> 0, True -> 255. ``uint16``: scaled as
  above. Other integer dtypes: accepted when every value lies in [0, 255].
- Floating point: **on the 0..255 scale** (the scale of uint8 images and of
  the exported graph's input), rounded to uint8; excursions below half a
  step are clipped. Values outside [0, 255], NaN or Inf are errors. A float
  image whose values all lie in [0, 1] (and are not all zero) is refused
  rather than guessed: it is almost surely a 0..1 image and would turn
  black; multiply it by 255.
- Empty arrays and any other ndim or channel count are errors.

Mask rules (:func:`read_mask`, :func:`as_bool_mask`)
----------------------------------------------------
- A file mask is crack where its value is above half the range (> 127 for
  8-bit, > 32767 for 16-bit). Colour masks use the largest colour channel, so
  a red, green or white annotation all count; alpha is ignored, unless every
  colour value is 0 and alpha varies (an annotation drawn only in alpha),
  where alpha is the mask.
- **0/1 masks**: a mask whose values are all 0 or 1 (and not all 0) is read as
  a label map, 1 = crack. Without this rule such files would silently read as
  empty.
- Arrays: bool as is; integers nonzero = crack; floats must hold only 0 and 1
  (threshold soft masks yourself).
"""

from __future__ import annotations

import os
import struct
import warnings
import zlib
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
from PIL import Image

from ..errors import ImageError, ImageReadError, InputError, OutputError
from .._files import atomic_write_bytes, check_input_file

#: Largest image, in pixels (width x height from the file header), that
#: :func:`read_image` and :func:`read_mask` will decode.
MAX_PIXELS = 150_000_000

# Pillow refuses files above 2 x Image.MAX_IMAGE_PIXELS on its own; we check
# first, with our own limit, so the error is ours and names the size.
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------
# arrays
# --------------------------------------------------------------------------

def _to_numpy(array: Any, what: str) -> np.ndarray:
    if isinstance(array, np.ndarray):
        # a subclass (np.matrix from scipy's .todense(), a masked array) keeps its own indexing rules,
        # which broke the conversions below: read its data as a plain array
        return np.asarray(array) if type(array) is not np.ndarray else array
    try:
        import torch  # torch only for tensor inputs: crackess.data works without it
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    else:
        if isinstance(array, torch.Tensor):
            return array.detach().cpu().numpy()
    raise ImageError(f"{what} must be a numpy array (or torch tensor), got {type(array).__name__}")


def _scale16(a: np.ndarray) -> np.ndarray:
    # (v * 255 + 32767) // 65535 is round(v * 255 / 65535) in integers.
    return ((a.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)


def _describe(a: np.ndarray) -> str:
    return f"shape {tuple(a.shape)}, dtype {a.dtype}"


def as_rgb_uint8(array: Any, *, name: str = "image", max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Validate an in-memory image and return it as ``(H, W, 3)`` uint8 RGB.

    Args:
        array: ``(H, W)``, ``(H, W, 1)``, ``(H, W, 3)`` or ``(H, W, 4)``
            numpy array (a torch tensor in the same HWC layout is accepted).
            Dtype and range rules are in the module docstring.
        name: what to call the array in error messages.
        max_pixels: refuse larger arrays (``H * W``) before converting anything; the
            default is the cap on image files, :data:`MAX_PIXELS`.

    Returns:
        C-contiguous ``(H, W, 3)`` uint8 array. A contiguous uint8 RGB input
        is returned as is, without a copy.

    Raises:
        ImageError: naming the problem (type, ndim, channels, empty, dtype,
            NaN/Inf, range).
    """
    a = _to_numpy(array, name)
    if a.ndim not in (2, 3):
        raise ImageError(f"{name} must have 2 or 3 dimensions (H, W[, C]), got {_describe(a)}")
    if a.shape[0] * a.shape[1] > max_pixels:
        # the same cap as image files, checked before any conversion allocates a copy
        raise ImageError(f"{name} has {a.shape[0]} x {a.shape[1]} = {a.shape[0] * a.shape[1] / 1e6:.0f} MP, above "
                         f"the cap of {max_pixels / 1e6:.0f} MP; pass max_pixels= to allow more")
    if a.size == 0:
        raise ImageError(f"{name} is empty ({_describe(a)})")
    if a.ndim == 3 and a.shape[2] not in (1, 2, 3, 4):
        hint = ""
        if a.shape[0] in (1, 2, 3, 4):
            hint = "; it looks channel-first, transpose it to (H, W, C)"
        raise ImageError(f"{name} must have 1, 2, 3 or 4 channels last, got {_describe(a)}{hint}")
    a = _values_to_uint8(_native_order(a), name)
    if a.ndim == 2:
        a = a[:, :, None]
    c = a.shape[2]
    if c in (1, 2):
        a = np.repeat(a[:, :, :1], 3, axis=2)
    elif c == 4:
        a = a[:, :, :3]
    return np.ascontiguousarray(a)


def _native_order(a: np.ndarray) -> np.ndarray:
    """The same values in the machine's byte order (dtype comparisons such as ``== np.uint16``
    are False for a big-endian array, which then took the wrong conversion rule)."""
    return a if a.dtype.isnative else a.astype(a.dtype.newbyteorder("="))


def _values_to_uint8(a: np.ndarray, name: str) -> np.ndarray:
    kind = a.dtype.kind
    if a.dtype == np.uint8:
        return a
    if kind == "b":
        return a.astype(np.uint8) * np.uint8(255)
    if a.dtype == np.uint16:
        return _scale16(a)
    if kind in "iu":
        lo, hi = int(a.min()), int(a.max())
        if lo < 0 or hi > 255:
            raise ImageError(
                f"{name} has dtype {a.dtype} with values in [{lo}, {hi}]; integer images other than "
                "uint8/uint16 must lie in [0, 255]"
            )
        return a.astype(np.uint8)
    if kind == "f":
        return float_image_to_uint8(a, name)
    raise ImageError(f"{name} has unsupported dtype {a.dtype}")


def float_image_to_uint8(a: np.ndarray, name: str = "image") -> np.ndarray:
    """Float pixels on the **0..255** scale -> uint8 (``round``), the one float rule of crackess.

    0..255 is the scale of uint8 images and of the exported graph's input.
    Excursions below half an 8-bit step are clipped. A float image whose
    values all lie in [0, 1] (and are not all zero) is refused: it is almost
    surely on the 0..1 scale and would otherwise turn black.
    """
    if not np.isfinite(a).all():
        n_nan = int(np.isnan(a).sum())
        n_inf = int(np.isinf(a).sum())
        raise ImageError(f"{name} contains non-finite values ({n_nan} NaN, {n_inf} Inf)")
    lo, hi = float(a.min()), float(a.max())
    if lo < -0.5 or hi > 255.5:
        raise ImageError(f"float {name} must lie in [0, 255], got values in [{lo:.4g}, {hi:.4g}]")
    if 0.0 < hi <= 1.0:
        raise ImageError(
            f"float {name} has values in [{lo:.4g}, {hi:.4g}]: it looks like a 0..1 image, but crackess reads "
            "float images on the 0..255 scale; multiply by 255 or pass uint8"
        )
    return np.rint(np.clip(a.astype(np.float32), 0.0, 255.0)).astype(np.uint8)


def as_bool_mask(mask: Any, *, name: str = "mask") -> np.ndarray:
    """Validate a binary mask and return it as ``(H, W)`` bool.

    Args:
        mask: ``(H, W)`` array or tensor; ``(H, W, 1)`` and ``(1, H, W)`` are
            squeezed. bool as is, integers nonzero = crack, floats must hold
            only 0 and 1.

    Raises:
        InputError: wrong type, ndim, empty, NaN, or soft float values.
    """
    try:
        m = _to_numpy(mask, name)
    except ImageError as exc:
        raise InputError(str(exc)) from None
    if m.ndim == 3 and 1 in (m.shape[0], m.shape[2]):
        m = m[0] if m.shape[0] == 1 else m[:, :, 0]
    if m.ndim != 2:
        raise InputError(f"{name} must be 2-D (H, W), got {_describe(m)}")
    if m.size == 0:
        raise InputError(f"{name} is empty ({_describe(m)})")
    m = _native_order(m)
    kind = m.dtype.kind
    if kind == "b":
        return m
    if kind in "iu":
        return m != 0
    if kind == "f":
        if not np.isfinite(m).all():
            raise InputError(f"{name} contains NaN or Inf")
        out = m != 0
        if not np.array_equal(m[out], np.ones(int(out.sum()), m.dtype)):
            raise InputError(
                f"float {name} must hold only 0 and 1; threshold soft masks first (e.g. probs > 0.5)"
            )
        return out
    raise InputError(f"{name} has unsupported dtype {m.dtype}")


# --------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------

def _check_file(path: Any, what: str) -> Path:
    return check_input_file(path, what, ImageReadError)


def _png_depth_and_colour(head: bytes) -> tuple[int, int] | None:
    """Bit depth and colour type from a PNG's IHDR, or None if not a PNG."""
    if len(head) < 29 or not head.startswith(_PNG_SIGNATURE) or head[12:16] != b"IHDR":
        return None
    return head[24], head[25]


#: Samples per pixel of each PNG colour type (gray, RGB, palette, gray + alpha, RGBA).
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
#: Adam7's seven passes: first column and row, column and row step.
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))


def _png_rows_missing(p: Path) -> str | None:
    """Why a PNG's image data is shorter than its header declares, or None when it is whole.

    Pillow decodes a PNG whose compressed data ends early (a zlib stream closed after 4 of 64
    rows) without an error and leaves the missing rows black; a frame read that way would be
    inspected as a real one. This inflates the ``IDAT`` data once more, counting bytes only, and
    compares them with the size the header implies (one filter byte per row, interlaced or not).
    """
    try:
        with open(p, "rb") as f:
            if f.read(8) != _PNG_SIGNATURE:
                return None
            inflate = zlib.decompressobj()
            expected = got = None
            row_bytes, rows, interlaced = 1, 0, False
            while True:
                head = f.read(8)
                if len(head) < 8:
                    break
                length, kind = struct.unpack(">I4s", head)
                data = f.read(length)
                f.seek(4, os.SEEK_CUR)                      # the chunk's CRC: Pillow checked it
                if kind == b"IHDR" and len(data) >= 13:
                    w, h, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", data[:13])
                    bits = depth * _PNG_CHANNELS.get(colour, 4)
                    row_bytes, rows, interlaced = 1 + (w * bits + 7) // 8, h, bool(interlace)
                    if interlaced:
                        expected = sum(((h - y0 + dy - 1) // dy) * (1 + (((w - x0 + dx - 1) // dx) * bits + 7) // 8)
                                       for x0, y0, dx, dy in _ADAM7 if w > x0 and h > y0)
                    else:
                        expected = h * row_bytes
                    got = 0
                elif kind == b"IDAT" and expected is not None and got is not None:
                    while data and got < expected:
                        got += len(inflate.decompress(data, 1 << 20))     # bounded: a bomb stays small
                        data = inflate.unconsumed_tail
                    if got >= expected:
                        return None
                elif kind == b"IEND":
                    break
    except (OSError, zlib.error, struct.error):
        return "its image data cannot be inflated"
    if expected is None or got is None:
        return None
    if got >= expected:
        return None
    if not interlaced:
        return f"its image data holds {got // row_bytes} of {rows} rows"
    return f"its image data holds {got} of {expected} bytes"


def _decode(p: Path, what: str, max_pixels: int) -> np.ndarray:
    """Header check, full decode and mode handling: (H, W) or (H, W, C) uint8/uint16/bool, alpha kept.

    The file is opened lazily, so an oversized header is refused before any
    pixel data is read, let alone decoded.
    """
    with open(p, "rb") as f:
        head = f.read(512)
    try:
        with warnings.catch_warnings():
            # Pillow warns above its own (lower) limit; ours is checked below.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(p)
    except Image.DecompressionBombError as exc:
        raise ImageReadError(
            f"{what} {p} is too large: it declares more pixels than Pillow will decode ({exc})"
        ) from None
    except Exception as exc:  # Pillow raises UnidentifiedImageError, SyntaxError, struct.error ...
        kind = "a text file" if _looks_like_text(head) else "not a recognised image format"
        raise ImageReadError(f"{what} {p} cannot be read: {kind} ({type(exc).__name__})") from None
    with im:
        w, h = im.size
        if w <= 0 or h <= 0:
            raise ImageReadError(f"{what} {p} declares an empty size {w}x{h}")
        if w * h > max_pixels:
            raise ImageReadError(
                f"{what} {p} declares {w}x{h} = {w * h / 1e6:.1f} MP, above the limit of "
                f"{max_pixels / 1e6:.0f} MP (possible decompression bomb); nothing was decoded"
            )
        frames = int(getattr(im, "n_frames", 1) or 1)
        if frames > 1:
            raise ImageReadError(
                f"{what} {p} holds {frames} pages or frames ({im.format}); crackess reads one image per file: "
                f"split it into single-page files"
            )
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                im.load()
        except Exception as exc:
            raise ImageReadError(
                f"{what} {p} is corrupt or truncated ({im.format or 'unknown'} {w}x{h}): "
                f"{type(exc).__name__}: {str(exc)[:200]}"
            ) from None
        if im.format == "PNG":
            missing = _png_rows_missing(p)
            if missing:
                raise ImageReadError(f"{what} {p} is corrupt or truncated (PNG {w}x{h}): {missing}")
        return _pil_to_array(im, head, p, what)


def _looks_like_text(head: bytes) -> bool:
    if not head:
        return False
    try:
        head.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return all(b >= 9 for b in head)


def _pil_to_array(im: Image.Image, head: bytes, p: Path, what: str) -> np.ndarray:
    """Decoded Pillow image -> (H, W) or (H, W, C) uint8/uint16 array, alpha kept."""
    mode = im.mode
    png = _png_depth_and_colour(head[:32])
    if png is not None and png[0] == 16 and png[1] in (2, 6):
        # Pillow keeps only the high byte of 16-bit colour PNGs; decode with
        # OpenCV instead (Pillow has already proved the file whole) so the
        # 16 -> 8 bit rule is the same for every file.
        arr = cv2.imdecode(np.fromfile(p, np.uint8), cv2.IMREAD_UNCHANGED)
        if arr is None or arr.dtype != np.uint16 or arr.ndim != 3:
            raise ImageReadError(f"{what} {p}: cannot decode 16-bit colour PNG")
        code = cv2.COLOR_BGRA2RGBA if arr.shape[2] == 4 else cv2.COLOR_BGR2RGB
        return cv2.cvtColor(arr, code)
    if mode in ("RGB", "L", "RGBA", "LA"):
        return np.asarray(im)
    if mode == "1":
        return np.asarray(im, dtype=bool)
    if mode.startswith("I;16"):
        return np.asarray(im).astype(np.uint16)
    if mode == "I":
        a = np.asarray(im)
        if a.min() < 0 or a.max() > 65535:
            raise ImageReadError(f"{what} {p}: 32-bit integer image with values outside 0..65535")
        return a.astype(np.uint16)
    if mode == "F":
        raise ImageReadError(f"{what} {p}: 32-bit float images are not supported; convert to 8 or 16 bit")
    if mode in ("P", "PA"):
        return np.asarray(im.convert("RGBA"))
    try:
        return np.asarray(im.convert("RGB"))
    except Exception as exc:
        raise ImageReadError(f"{what} {p}: unsupported image mode {mode!r} ({exc})") from None


def read_image(path: str | os.PathLike, *, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB.

    Conversion rules are in the module docstring (gray replicated, alpha
    dropped, 16-bit scaled, EXIF orientation not applied).

    Raises:
        ImageReadError: missing file, directory, zero bytes, not an image
            (e.g. text named ``.jpg``), truncated or corrupt data, or a header
            size above ``max_pixels`` (checked before decoding).
    """
    p = _check_file(path, "image")
    arr = _decode(p, "image", max_pixels)
    return as_rgb_uint8(arr, name=f"image {p.name}")


def read_mask(path: str | os.PathLike, *, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Read a mask file as ``(H, W)`` bool, True = crack.

    Rules (module docstring): value above half the range is crack, colour
    masks use their largest colour channel, all-0/1 files are label maps.

    Raises:
        ImageReadError: as :func:`read_image`.
    """
    p = _check_file(path, "mask")
    a = _decode(p, "mask", max_pixels)
    if a.dtype == bool:
        return a if a.ndim == 2 else cast(np.ndarray, a.any(axis=2))
    if a.ndim == 3:
        n_colour = 3 if a.shape[2] >= 3 else 1
        colour = a[:, :, :n_colour].max(axis=2)
        has_alpha = a.shape[2] in (2, 4)
        if has_alpha and not colour.any() and a[:, :, -1].min() != a[:, :, -1].max():
            # Black everywhere, drawn only in alpha: some tools annotate that way.
            colour = a[:, :, -1]
        a = colour
    half = 32767 if a.dtype == np.uint16 else 127
    hi = int(a.max())
    if hi == 1:
        return a == 1
    return a > half


def read_class_map(path: str | os.PathLike, *, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Read a single-channel class map (one integer code per pixel) as ``(H, W)`` int32.

    Raises:
        ImageReadError: as :func:`read_image`, or a file with colour channels that differ
            (a class map holds one code per pixel).
    """
    p = _check_file(path, "class map")
    a = _decode(p, "class map", max_pixels)
    if a.ndim == 3:
        if any(not np.array_equal(a[:, :, 0], a[:, :, c]) for c in range(1, min(a.shape[2], 3))):
            raise ImageReadError(f"class map {p.name} has colour channels that differ; expected one code per pixel")
        a = a[:, :, 0]
    return a.astype(np.int32)


def write_png_atomic(path: str | os.PathLike, array: Any) -> Path:
    """Write an array as PNG, atomically (temporary file, fsync, rename).

    Args:
        path: destination ending in ``.png``; missing parent folders are made.
        array: ``(H, W)`` bool (written 0/255), uint8 or uint16 gray;
            ``(H, W, 3)`` uint8 RGB; ``(H, W, 4)`` uint8 RGBA.

    Returns:
        The path written.

    Raises:
        InputError: wrong suffix, shape or dtype.
        OutputError: the file could not be written.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise InputError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    p = Path(path)
    if p.suffix.lower() != ".png":
        raise InputError(f"write_png_atomic writes PNG; the path must end in .png, got {p.name!r}")
    a = _to_numpy(array, "array")
    if a.size == 0:
        raise InputError(f"cannot write an empty array ({_describe(a)})")
    if a.ndim == 2 and a.dtype == bool:
        a = a.astype(np.uint8) * np.uint8(255)
    if a.ndim == 2 and a.dtype in (np.uint8, np.uint16):
        # OpenCV writes 16-bit gray faithfully; Pillow's I;16 path is lossy on some versions.
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(a))
    elif a.ndim == 3 and a.shape[2] in (3, 4) and a.dtype == np.uint8:
        code = cv2.COLOR_RGB2BGR if a.shape[2] == 3 else cv2.COLOR_RGBA2BGRA
        ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(a), code))
    else:
        raise InputError(
            "write_png_atomic takes (H, W) bool/uint8/uint16, (H, W, 3) or (H, W, 4) uint8; "
            f"got {_describe(a)}"
        )
    if not ok:  # pragma: no cover - OpenCV fails only on absurd sizes
        raise OutputError(f"PNG encoding failed for {p}")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        return atomic_write_bytes(p, buf.tobytes())
    except OSError as exc:
        raise OutputError(f"cannot write {p}: {exc.strerror or exc}") from None


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(width, height)`` from the file header, without decoding pixels.

    Raises:
        ImageReadError: missing, empty or unreadable file.
    """
    p = _check_file(path, "image")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(p) as im:
                return im.size
    except Image.DecompressionBombError:
        raise ImageReadError(f"image {p} is too large to decode") from None
    except Exception as exc:
        raise ImageReadError(f"image {p} cannot be read: {type(exc).__name__}") from None


__all__ = [
    "MAX_PIXELS",
    "as_rgb_uint8",
    "float_image_to_uint8",
    "as_bool_mask",
    "read_image",
    "read_mask",
    "read_class_map",
    "write_png_atomic",
    "image_size",
]
