"""Generated inputs and the one property every public entry point must keep.

The property: a call gives a valid result, or raises a subclass of
:class:`crackess.CrackessError` whose message names the problem. Any other
exception (or a wrong-shaped result) is a bug.

Used by the quick hypothesis suite in ``tests/fuzz`` and by the long run in
``benchmarks/faults/fuzz_long.py`` (same strategies, many more cases).
Inputs are drawn as small recipes (shape, dtype, fill, seed) and built with
numpy, so hypothesis stays cheap even for 1000s of cases.
"""

from __future__ import annotations

import io
import os
import pickle
import zlib
import struct
from pathlib import Path

import numpy as np
import torch
from hypothesis import strategies as st

import crackess
from crackess.errors import CrackessError

# --------------------------------------------------------------------------- images

DTYPES = ["uint8", "uint16", "int8", "int16", "int32", "int64", "float16", "float32", "float64", "bool",
          "complex64", "object", "U1", "datetime64[s]"]
FILLS = ["random", "zeros", "ones", "max", "unit", "nan", "inf", "neg", "big"]


@st.composite
def image_shapes(draw):
    h = draw(st.integers(1, 40))
    w = draw(st.integers(1, 40))
    return draw(st.sampled_from([
        (h, w, 3), (h, w, 3), (h, w, 3), (h, w, 3), (h, w, 3), (h, w, 3), (h, w), (h, w, 1), (h, w, 2), (h, w, 4), (3, h, w),
        (0, 0, 3), (0, w, 3), (h, 0, 3), (1, 1, 3), (1, 300, 3), (300, 1, 3), (2, 200, 3), (h, w, 3, 1), (h,),
        (h, w, 5),
    ]))


def build_array(shape, dtype: str, fill: str, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    dt = np.dtype(dtype)
    if dt.kind in "OUM":
        base = rng.integers(0, 255, size=shape)
        return base.astype(dt)
    if dt.kind == "b":
        return rng.random(shape) > 0.5
    if fill == "zeros":
        return np.zeros(shape, dt)
    if fill == "ones":
        return np.ones(shape, dt)
    if fill == "max":
        v = np.iinfo(dt).max if dt.kind in "iu" else 255.0
        return np.full(shape, v, dt)
    if fill == "unit":
        return rng.random(shape).astype(dt)
    if fill == "big":
        return (rng.random(shape) * 1e6).astype(dt)
    if dt.kind in "iu":
        info = np.iinfo(dt)
        lo = info.min if fill == "neg" else 0
        return rng.integers(lo, int(info.max) + 1, size=shape, dtype=dt) if shape else np.zeros(shape, dt)
    a = (rng.random(shape) * 255).astype(dt)
    if a.size and fill in ("nan", "inf", "neg"):
        flat = a.reshape(-1)
        idx = rng.integers(0, flat.size, size=max(1, flat.size // 10))
        flat[idx] = {"nan": np.nan, "inf": np.inf, "neg": -7.0}[fill]
    return a


@st.composite
def images(draw, max_aspect: float | None = None):
    """A numpy array (any dtype/shape), a torch tensor, a list of images, or a non-array.

    Half the cases are valid uint8 RGB (extreme aspect ratios included) so the
    models run; ``max_aspect`` leaves out images more elongated than that.
    """
    kind = draw(st.sampled_from(["valid"] * 8 + ["array"] * 6 + ["tensor", "list", "other"]))
    if kind == "valid":
        shape = draw(st.sampled_from([(draw(st.integers(1, 48)), draw(st.integers(1, 48)), 3)] * 4 +
                                     [(1, 1, 3), (1, 300, 3), (300, 1, 3), (2, 200, 3), (3, 129, 3)]))
        if max_aspect is not None and max(shape[:2]) / min(shape[:2]) > max_aspect:
            shape = (shape[0], shape[0], 3)
        a = build_array(shape, "uint8", "random", draw(st.integers(0, 2**31 - 1)))
        return a[::-1] if draw(st.booleans()) else a
    if kind == "other":
        return draw(st.sampled_from([None, 3, "image.jpg", [[1, 2], [3]], b"\x00" * 12, {"a": 1}, []]))
    shape = draw(image_shapes())
    dtype = draw(st.sampled_from(["uint8"] * 6 + ["float32"] * 2 + DTYPES))
    fill = "random" if dtype == "uint8" else draw(st.sampled_from(FILLS))
    a = build_array(shape, dtype, fill,
                    draw(st.integers(0, 2**31 - 1)))
    if kind == "array":
        if a.ndim >= 2 and draw(st.booleans()):
            a = a[::-1, ::-1]  # negative strides
        return a
    if kind == "tensor":
        if a.dtype.kind in "OUMc" or a.dtype == np.uint16:
            a = a.astype(np.uint8) if a.dtype.kind not in "OUM" else np.zeros(shape, np.uint8)
        t = torch.from_numpy(np.ascontiguousarray(a))
        if t.dim() == 3:
            t = t.permute(2, 0, 1) if draw(st.booleans()) else t
        return t
    return [a, a.copy()]


def image_hw(image):
    """(H, W) the result must have, for inputs that are plain single images."""
    if isinstance(image, np.ndarray) and image.ndim >= 2:
        return image.shape[:2]
    return None


BOX_KINDS = ["none", "good", "good", "range", "inverted", "nan", "empty", "long", "shape", "ragged", "text",
             "single", "tensor", "degenerate"]


@st.composite
def boxes(draw, hw=(40, 40), exclude=()):
    h, w = hw
    kind = draw(st.sampled_from([k for k in BOX_KINDS if k not in exclude]))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    if kind == "none":
        return None
    if kind == "empty":
        return draw(st.sampled_from([[], np.zeros((0, 4)), np.zeros((0,))]))
    if kind == "shape":
        return rng.random(draw(st.sampled_from([(3, 5), (2,), (2, 2, 4), (4, 1)]))) * w
    if kind == "ragged":
        return [[0, 0, 5, 5], [1, 2, 3]]
    if kind == "text":
        return draw(st.sampled_from(["0 0 5 5", [["a", "b", "c", "d"]], object()]))
    k = 1000 if kind == "long" else draw(st.integers(1, 6))
    x1 = rng.uniform(0, w * 0.8, k)
    y1 = rng.uniform(0, h * 0.8, k)
    b = np.stack([x1, y1, x1 + rng.uniform(1, w, k), y1 + rng.uniform(1, h, k)], 1)
    if kind == "range":
        b = b * rng.choice([-3.0, 3.0, 1e9, -1e9], size=(k, 1))
    elif kind == "inverted":
        b = b[:, [2, 3, 0, 1]]
    elif kind == "nan":
        b[rng.integers(0, k), rng.integers(0, 4)] = rng.choice([np.nan, np.inf, -np.inf])
    elif kind == "degenerate":
        b[:, 2] = b[:, 0]
    if kind == "single":
        return b[0]
    if kind == "tensor":
        return torch.from_numpy(b).float()
    return b if draw(st.booleans()) else b.tolist()


# --------------------------------------------------------------------------- the property

class PropertyViolation(AssertionError):
    """An entry point broke the contract (wrong exception type, empty message, bad result)."""


def expect_typed_error(exc: BaseException, *words: str) -> str:
    """``exc`` must be a CrackessError with a message naming the problem (one of ``words`` in it)."""
    if not isinstance(exc, CrackessError):
        raise PropertyViolation(f"untyped error {type(exc).__module__}.{type(exc).__name__}: {exc}") from exc
    msg = str(exc)
    if len(msg) < 12:
        raise PropertyViolation(f"{type(exc).__name__} message does not say what is wrong: {msg!r}") from exc
    if words and not any(w.lower() in msg.lower() for w in words):
        raise PropertyViolation(f"{type(exc).__name__} message names none of {words}: {msg!r}") from exc
    return type(exc).__name__


def check_pipeline(pipe, image, bxs) -> str:
    """Run the pipeline; return ``"ok"`` or the error type name; raise PropertyViolation otherwise."""
    try:
        res = pipe(image, boxes=bxs)
    except Exception as exc:  # noqa: BLE001 - the point is to classify every exception
        return expect_typed_error(exc, "image", "box", "tensor", "dtype", "shape")
    results = res if isinstance(res, list) else [res]
    batch = isinstance(image, (list, tuple)) or (isinstance(image, torch.Tensor) and image.dim() == 4)
    if batch != isinstance(res, list):
        raise PropertyViolation(f"single/batch mismatch: input {type(image).__name__}, result {type(res).__name__}")
    for r in results:
        if not isinstance(r, crackess.CrackResult):
            raise PropertyViolation(f"result is {type(r).__name__}, not CrackResult")
        if r.mask.dtype != bool or r.mask.ndim != 2:
            raise PropertyViolation(f"mask dtype {r.mask.dtype} shape {r.mask.shape}")
    hw = image_hw(image)
    if hw is not None and results[0].mask.shape != hw:
        raise PropertyViolation(f"mask shape {results[0].mask.shape} != image H x W {hw}")
    if isinstance(image, list):
        for r, im in zip(results, image):
            if isinstance(im, np.ndarray) and r.mask.shape != im.shape[:2]:
                raise PropertyViolation(f"batch mask shape {r.mask.shape} != image {im.shape[:2]}")
    return "ok"


def check_predictor(pred, coords, labels, batch: bool) -> str:
    try:
        if batch:
            out = pred.predict_batch(point_coords=coords, point_labels=labels)
        else:
            out = pred.predict(point_coords=coords, point_labels=labels)
    except Exception as exc:  # noqa: BLE001
        return expect_typed_error(exc, "point", "prompt", "label", "box")
    masks, iou, low = out
    h, w = pred.original_size
    if masks.shape[-2:] != (h, w) or len(iou) != masks.shape[0 if not batch else 0]:
        raise PropertyViolation(f"predictor masks {masks.shape}, iou {iou.shape} for a {h}x{w} image")
    return "ok"


@st.composite
def point_prompts(draw, hw=(32, 40)):
    h, w = hw
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    batch = draw(st.booleans())
    k = draw(st.integers(1, 3))
    n = draw(st.integers(0, 5))
    shape = (k, n) if batch else (n,)
    coords = np.stack([rng.uniform(0, w, shape), rng.uniform(0, h, shape)], -1)
    labels = rng.integers(-1, 2, shape)
    kind = draw(st.sampled_from(["good", "label", "label", "float_label", "nan_label", "coord_nan", "outside",
                                 "mismatch", "none_labels", "text", "bool_label"]))
    if kind == "label" and labels.size:
        labels.reshape(-1)[0] = draw(st.sampled_from([2, -2, 7, 255, -100, 10**12]))
    elif kind == "float_label":
        labels = labels.astype(float) + draw(st.sampled_from([0.5, 0.0, 1e-9]))
    elif kind == "nan_label":
        labels = labels.astype(float)
        if labels.size:
            labels.reshape(-1)[0] = np.nan
    elif kind == "coord_nan" and coords.size:
        coords.reshape(-1)[0] = np.nan
    elif kind == "outside" and coords.size:
        coords.reshape(-1, 2)[0] = [-5.0, h * 10.0]
    elif kind == "mismatch":
        labels = rng.integers(0, 2, (n + 1,))
    elif kind == "none_labels":
        labels = None
    elif kind == "text":
        labels = ["pos"] * n
    elif kind == "bool_label":
        labels = labels > 0
    return coords, labels, batch


# --------------------------------------------------------------------------- checkpoints

def small_checkpoints(folder: Path) -> dict[str, Path]:
    """Valid tiny checkpoints: {"edgesam": ..., "yolov8": ..., "kernel_head": ...}."""
    from crackess.detect import YOLOv8
    from crackess.refine.kernel_head import KernelHead
    from crackess.segment import EdgeSAM
    from crackess.checkpoints import atomic_save, make_checkpoint

    folder.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    out = {"edgesam": folder / "seg.pt", "yolov8": folder / "det.pt", "kernel_head": folder / "head.pt"}
    EdgeSAM(img_size=64).save(out["edgesam"])
    det = YOLOv8(scale="n", nc=1)
    atomic_save(make_checkpoint("yolov8", det.state_dict(), {"imgsz": 64}), out["yolov8"])
    head = KernelHead()
    atomic_save(make_checkpoint("kernel-head", head.state_dict()), out["kernel_head"])
    return out


def loaders():
    from crackess.detect import YOLOv8
    from crackess.refine.kernel_head import KernelHead
    from crackess.segment import EdgeSAM

    return {"edgesam": EdgeSAM.from_checkpoint, "yolov8": YOLOv8.from_checkpoint,
            "kernel_head": KernelHead.from_checkpoint}


class _Reduce:
    """Pickles as ``func(*args)``: a file naming another global (never called by a safe loader)."""

    def __init__(self, func, args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def hostile_payloads(marker: Path) -> dict[str, bytes]:
    """Files whose pickles name globals off every allow-list. Loading one must create no ``marker``."""
    evil = _Reduce(os.mkdir, (str(marker),))
    buf = io.BytesIO()
    torch.save({"state_dict": {"w": evil}}, buf)
    legacy = io.BytesIO()
    torch.save({"model": evil}, legacy, _use_new_zipfile_serialization=False)
    # Hand-written protocol-0 pickle naming builtins.eval.
    raw = b"cbuiltins\neval\n(S'__import__(\"os\").mkdir(" + repr(str(marker)).encode() + b")'\ntR."
    return {
        "zip_reduce": buf.getvalue(),
        "legacy_reduce": legacy.getvalue(),
        "raw_eval": raw,
        "plain_pickle": pickle.dumps({"model": evil}),
        "ultralytics_like": _trainer_zip(b"\x80\x02cultralytics.nn.tasks\nSegmentationModel\n)\x81}b."),
        "numpy_global": pickle.dumps(np.zeros(3)),
    }


def _trainer_zip(data_pkl: bytes) -> bytes:
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("archive/data.pkl", data_pkl)
        zf.writestr("archive/byteorder", "little")
        zf.writestr("archive/version", "3\n")
    return buf.getvalue()


@st.composite
def checkpoint_mutations(draw):
    """(source arch, loader arch, mutation, seed)."""
    src = draw(st.sampled_from(["edgesam", "yolov8", "kernel_head"]))
    loader = draw(st.sampled_from(["edgesam", "yolov8", "kernel_head"]))
    mut = draw(st.sampled_from(["truncate", "truncate", "bitflip", "bitflip", "bytes", "zero", "wrong_arch",
                                "state_edit", "text", "hostile", "legacy_truncate"]))
    return src, loader, mut, draw(st.integers(0, 2**31 - 1))


def mutate_checkpoint(data: bytes, mut: str, seed: int, src_path: Path, marker: Path) -> bytes:
    rng = np.random.default_rng(seed)
    if mut == "truncate":
        return data[: int(rng.integers(0, len(data)))]
    if mut == "bitflip":
        b = bytearray(data)
        for _ in range(int(rng.integers(1, 9))):
            i = int(rng.integers(0, len(b)))
            b[i] ^= 1 << int(rng.integers(0, 8))
        return bytes(b)
    if mut == "bytes":
        return rng.integers(0, 256, int(rng.integers(1, 4096)), dtype=np.uint8).tobytes()
    if mut == "zero":
        return b""
    if mut == "text":
        return b"version https://git-lfs.github.com/spec/v1\noid sha256:abc\nsize 123\n"
    if mut == "hostile":
        payloads = hostile_payloads(marker)
        return payloads[sorted(payloads)[int(rng.integers(0, len(payloads)))]]
    if mut == "legacy_truncate":
        obj = torch.load(src_path, weights_only=True)
        buf = io.BytesIO()
        torch.save(obj, buf, _use_new_zipfile_serialization=False)
        d = buf.getvalue()
        return d[: int(rng.integers(0, len(d)))]
    obj = torch.load(src_path, weights_only=True)
    if mut == "state_edit":
        sd = obj["state_dict"]
        keys = sorted(sd)
        k = keys[int(rng.integers(0, len(keys)))]
        how = seed % 6
        if how == 0:
            del sd[k]
        elif how == 1:
            sd["extra.weight"] = torch.zeros(2)
        elif how == 2:
            sd[k] = torch.zeros(tuple(s + 1 for s in sd[k].shape) or (2,))
        elif how == 3:
            sd[k] = "not a tensor"
        elif how == 4:
            obj["config"] = {"img_size": "big", "dim": -3, "nope": 1}
        else:
            obj = obj["state_dict"]  # bare state dict
    elif mut == "wrong_arch":
        obj["arch"] = ["edgesam", "yolov8", "kernel-head", "resnet", 7][int(rng.integers(0, 5))]
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def check_checkpoint(load, path: Path, marker: Path) -> str:
    try:
        model = load(path)
    except Exception as exc:  # noqa: BLE001
        kind = expect_typed_error(exc, path.name, "checkpoint", "refusing", "state dict", "global")
    else:
        if not isinstance(model, torch.nn.Module):
            raise PropertyViolation(f"loader returned {type(model).__name__}")
        kind = "ok"
    if marker.exists():
        raise PropertyViolation(f"loading {path.name} ran code named in the file (marker {marker.name} created)")
    return kind


# --------------------------------------------------------------------------- image files

def encode_image(arr: np.ndarray, fmt: str) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format=fmt)
    return buf.getvalue()


def png_bomb(w: int, h: int) -> bytes:
    """A PNG whose header declares ``w x h`` 1-bit gray pixels, with a tiny (deflate-bomb) IDAT."""
    def chunk(tag: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + tag + body + struct.pack(">I", zlib.crc32(tag + body) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 1, 0, 0, 0, 0)
    row = b"\x00" + b"\x00" * ((w + 7) // 8)
    comp = zlib.compressobj(9)
    idat = b"".join(comp.compress(row) for _ in range(min(h, 2000))) + comp.flush()
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def jpeg_huge_header(data: bytes, w: int, h: int) -> bytes:
    """Rewrite a baseline JPEG's SOF0 size fields to ``w x h``."""
    i = data.find(b"\xff\xc0")
    if i < 0:
        return data
    b = bytearray(data)
    b[i + 5:i + 9] = struct.pack(">HH", h, w)
    return bytes(b)


@st.composite
def image_files(draw):
    """(file name, bytes, max_pixels)."""
    fmt, ext = draw(st.sampled_from([("PNG", ".png"), ("JPEG", ".jpg"), ("BMP", ".bmp"), ("TIFF", ".tif"),
                                     ("WEBP", ".webp")]))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    h, w = draw(st.integers(1, 24)), draw(st.integers(1, 24))
    mode = draw(st.sampled_from(["rgb", "gray", "rgba", "gray16"]))
    if mode == "gray16" and fmt in ("PNG", "TIFF"):
        arr = rng.integers(0, 65536, (h, w), dtype=np.uint16)
    elif mode == "rgba" and fmt in ("PNG", "TIFF", "WEBP"):
        arr = rng.integers(0, 256, (h, w, 4), dtype=np.uint8)
    elif mode == "gray":
        arr = rng.integers(0, 256, (h, w), dtype=np.uint8)
    else:
        arr = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    data = encode_image(arr, fmt)
    mut = draw(st.sampled_from(["none", "truncate", "truncate", "bitflip", "zero", "text", "random", "bomb",
                                "jpeg_header", "small_limit"]))
    max_pixels = None
    if mut == "truncate":
        data = data[: int(rng.integers(1, max(2, len(data))))]
    elif mut == "bitflip":
        b = bytearray(data)
        for _ in range(int(rng.integers(1, 6))):
            i = int(rng.integers(0, len(b)))
            b[i] ^= 1 << int(rng.integers(0, 8))
        data = bytes(b)
    elif mut == "zero":
        data = b""
    elif mut == "text":
        data, ext = "this is not an image, just text\n".encode() * int(rng.integers(1, 20)), ".jpg"
    elif mut == "random":
        data = rng.integers(0, 256, int(rng.integers(1, 2048)), dtype=np.uint8).tobytes()
    elif mut == "bomb":
        data, ext = png_bomb(int(rng.integers(13000, 60000)), int(rng.integers(13000, 60000))), ".png"
    elif mut == "jpeg_header":
        data, ext = jpeg_huge_header(encode_image(rng.integers(0, 256, (8, 8, 3), dtype=np.uint8), "JPEG"),
                                     int(rng.integers(1, 65535)), int(rng.integers(1, 65535))), ".jpg"
    elif mut == "small_limit":
        max_pixels = max(1, h * w - 1)
    return f"f{seed % 1000}{ext}", data, max_pixels


def check_read_image(path: Path, max_pixels: int | None) -> str:
    from crackess.data.io import read_image

    try:
        a = read_image(path) if max_pixels is None else read_image(path, max_pixels=max_pixels)
    except Exception as exc:  # noqa: BLE001
        return expect_typed_error(exc, path.name)
    if not (isinstance(a, np.ndarray) and a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3 and a.size):
        raise PropertyViolation(f"read_image returned {type(a).__name__} {getattr(a, 'shape', None)}")
    return "ok"
