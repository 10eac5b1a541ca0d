"""Augmentations that suit cracks, as composable seeded callables.

Every transform is ``t(sample, rng) -> Sample`` with ``rng`` a
``numpy.random.Generator``: the same generator state gives the same output,
and geometric changes are applied identically to image and mask.

Why these and not others:

- **Flips and 90 degree rotations** are exact pixel permutations: cracks run
  in every direction, and a thin crack keeps every pixel.
- **No arbitrary-angle rotation or shear**: interpolation blurs one-pixel
  cracks into grey the mask cannot follow, and the corners need fill.
- **Scale then crop** changes apparent crack width, which varies with camera
  distance. The mask is resized as a float with the same interpolation as
  the image and thresholded at 0.5, so mask edges follow image edges; a crack
  thinner than about ``1 / scale`` pixels can vanish on downscaling, as it
  would in a real lower-resolution photo. Padding, where the scaled image is
  smaller than the crop, reflects image and mask alike (no black frame that a
  model could learn).
- **Colour jitter** (brightness, contrast, saturation, hue) touches only the
  image: surfaces and lighting vary, crack geometry does not.
- **Painted markings** (:class:`PaintedMarkings`) add hard negatives that the
  training sets lack: the straight, high-contrast edge of a lane line is the
  commonest false crack on road frames. Paint hides what it covers, so the
  mask is cleared under it.
- **Joints** (:class:`SawCutJoints`) add the other false crack of survey frames:
  the joint between two concrete slabs (or a saw cut), a thin dark groove
  that runs dead straight across the road. A crack wanders; a joint does not.
"""

from __future__ import annotations

from typing import Callable, Sequence, SupportsInt, cast

import cv2
import numpy as np

from ..errors import InputError
from .sample import Sample


def _check_rng(rng: object) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return rng


def _check_prob(name: str, p: float) -> float:
    if not 0.0 <= float(p) <= 1.0:
        raise InputError(f"{name} must be a probability in [0, 1], got {p!r}")
    return float(p)


def _replace(sample: Sample, image: np.ndarray, mask: np.ndarray,
             geometry: Callable[[np.ndarray], np.ndarray] | None = None) -> Sample:
    """``sample`` with a new image and mask; ``geometry`` (the same pixel move as the mask's)
    is applied to its ignore map, which a photometric change keeps as it is."""
    ig = sample.ignore
    if ig is not None and geometry is not None:
        ig = np.ascontiguousarray(geometry(ig))
    return Sample(image=np.ascontiguousarray(image), mask=np.ascontiguousarray(mask), stem=sample.stem,
                  source=sample.source, ignore=ig)


class Compose:
    """Apply transforms in order, all drawing from the same generator."""

    def __init__(self, transforms: Sequence[Callable[[Sample, np.random.Generator], Sample]]):
        for t in transforms:
            if not callable(t):
                raise InputError(f"Compose takes callables, got {type(t).__name__}")
        self.transforms = list(transforms)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        _check_rng(rng)
        for t in self.transforms:
            sample = t(sample, rng)
        return sample

    def __repr__(self) -> str:
        return f"Compose({self.transforms!r})"


class RandomFlip:
    """Flip left-right with probability ``p_h`` and up-down with ``p_v``."""

    def __init__(self, p_h: float = 0.5, p_v: float = 0.5):
        self.p_h = _check_prob("p_h", p_h)
        self.p_v = _check_prob("p_v", p_v)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        _check_rng(rng)
        im, m = sample.image, sample.mask
        # Always draw both numbers so later transforms see the same stream.
        fh, fv = rng.random() < self.p_h, rng.random() < self.p_v
        def move(a: np.ndarray) -> np.ndarray:
            a = a[:, ::-1] if fh else a
            return a[::-1] if fv else a
        return _replace(sample, move(im), move(m), move) if (fh or fv) else sample

    def __repr__(self) -> str:
        return f"RandomFlip(p_h={self.p_h}, p_v={self.p_v})"


class RandomRot90:
    """With probability ``p`` rotate by 90, 180 or 270 degrees (equally likely).

    A non-square ``(H, W)`` sample becomes ``(W, H)`` for 90 and 270.
    """

    def __init__(self, p: float = 0.75):
        self.p = _check_prob("p", p)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        _check_rng(rng)
        go, k = rng.random() < self.p, int(rng.integers(1, 4))
        if not go:
            return sample
        def move(a: np.ndarray) -> np.ndarray:
            return np.rot90(a, k, axes=(0, 1))
        return _replace(sample, move(sample.image), move(sample.mask), move)

    def __repr__(self) -> str:
        return f"RandomRot90(p={self.p})"


def _resize_pair(image: np.ndarray, mask: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    down = h < image.shape[0] or w < image.shape[1]
    interp = cv2.INTER_AREA if down else cv2.INTER_LINEAR
    im = cv2.resize(image, (w, h), interpolation=interp)
    return im, _resize_bool(mask, h, w, interp)


def _resize_bool(mask: np.ndarray, h: int, w: int, interp: int | None = None) -> np.ndarray:
    if interp is None:
        interp = cv2.INTER_AREA if (h < mask.shape[0] or w < mask.shape[1]) else cv2.INTER_LINEAR
    return cv2.resize(mask.astype(np.float32), (w, h), interpolation=interp) >= 0.5


class Resize:
    """Resize to a fixed ``(H, W)`` (deterministic; the rng is not used)."""

    def __init__(self, size: tuple[int, int]):
        self.size = _check_size(size)

    def __call__(self, sample: Sample, rng: np.random.Generator | None = None) -> Sample:
        h, w = self.size
        if sample.mask.shape == (h, w):
            return sample
        im, m = _resize_pair(sample.image, sample.mask, h, w)
        return _replace(sample, im, m, lambda a: _resize_bool(a, h, w))

    def __repr__(self) -> str:
        return f"Resize(size={self.size})"


def _check_size(size) -> tuple[int, int]:
    try:
        if np.isscalar(size):
            # np.isscalar also admits str/bytes/complex; int() raises on the bad ones, caught below.
            h = w = int(cast(SupportsInt, size))
        else:
            h, w = int(size[0]), int(size[1])
    except (TypeError, ValueError, IndexError):
        raise InputError(f"size must be an int or (H, W), got {size!r}") from None
    if h <= 0 or w <= 0:
        raise InputError(f"size must be positive, got {size!r}")
    return h, w


class RandomScaleCrop:
    """Rescale by a random factor, then take a random ``size`` crop.

    Args:
        size: output ``(H, W)`` (or one int for square).
        scale: ``(lo, hi)`` range of the factor, drawn log-uniformly so that
            halving and doubling are equally likely.
        prefer_crack: try up to ``tries`` crop positions and keep the first
            that holds a crack pixel (when the scaled mask has any), so that
            most crops of sparse crack images are not empty.

    Output is always ``size``; a scaled image smaller than the crop is
    reflect-padded, image and mask alike.
    """

    def __init__(self, size: int | tuple[int, int], scale: tuple[float, float] = (0.75, 1.33),
                 prefer_crack: bool = True, tries: int = 10):
        self.size = _check_size(size)
        lo, hi = float(scale[0]), float(scale[1])
        if not (0 < lo <= hi):
            raise InputError(f"scale must be (lo, hi) with 0 < lo <= hi, got {scale!r}")
        if tries < 1:
            raise InputError(f"tries must be >= 1, got {tries!r}")
        self.scale = (lo, hi)
        self.prefer_crack = bool(prefer_crack)
        self.tries = int(tries)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        _check_rng(rng)
        lo, hi = self.scale
        s = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        H, W = sample.mask.shape
        h2, w2 = max(1, round(H * s)), max(1, round(W * s))
        im, m = (sample.image, sample.mask) if (h2, w2) == (H, W) else _resize_pair(sample.image, sample.mask,
                                                                                      h2, w2)
        th, tw = self.size
        ph, pw = max(0, th - h2), max(0, tw - w2)
        pad = ((ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2))
        if ph or pw:
            # numpy's reflect handles pads longer than the side (and a 1-pixel side).
            im = np.pad(im, pad + ((0, 0),), mode="reflect")
            m = np.pad(m, pad, mode="reflect")
        h3, w3 = m.shape
        want_crack = self.prefer_crack and bool(m.any())
        y = x = 0
        for _ in range(self.tries):
            y = int(rng.integers(0, h3 - th + 1))
            x = int(rng.integers(0, w3 - tw + 1))
            if not want_crack or m[y:y + th, x:x + tw].any():
                break

        def move(a: np.ndarray) -> np.ndarray:
            a = a if (h2, w2) == (H, W) else _resize_bool(a, h2, w2)
            a = np.pad(a, pad, mode="reflect") if (ph or pw) else a
            return a[y:y + th, x:x + tw]
        return _replace(sample, im[y:y + th, x:x + tw], m[y:y + th, x:x + tw], move)

    def __repr__(self) -> str:
        return f"RandomScaleCrop(size={self.size}, scale={self.scale}, prefer_crack={self.prefer_crack})"


class ColorJitter:
    """Random brightness, contrast, saturation and hue; the mask is untouched.

    Factors are drawn uniformly: brightness and contrast and saturation from
    ``[1 - v, 1 + v]``, hue shift from ``[-hue, hue]`` of a full turn. They are
    applied in that fixed order, in float32, then rounded back to uint8.
    """

    def __init__(self, brightness: float = 0.25, contrast: float = 0.25, saturation: float = 0.25,
                 hue: float = 0.02, p: float = 0.8):
        for name, v in (("brightness", brightness), ("contrast", contrast), ("saturation", saturation)):
            if not 0 <= v < 1:
                raise InputError(f"{name} must be in [0, 1), got {v!r}")
        if not 0 <= hue <= 0.5:
            raise InputError(f"hue must be in [0, 0.5], got {hue!r}")
        self.brightness, self.contrast, self.saturation, self.hue = brightness, contrast, saturation, hue
        self.p = _check_prob("p", p)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        _check_rng(rng)
        go = rng.random() < self.p
        # float32 factors keep the image float32 (NumPy's stubs widen a Python float to float64)
        fb, fc, fs = (np.float32(rng.uniform(1 - v, 1 + v)) for v in (self.brightness, self.contrast, self.saturation))
        fh = rng.uniform(-self.hue, self.hue)
        if not go:
            return sample
        im = sample.image.astype(np.float32)
        im *= fb
        gray_w = np.array([0.299, 0.587, 0.114], np.float32)
        mean = np.float32((im @ gray_w).mean())
        im = (im - mean) * fc + mean
        gray = (im @ gray_w)[:, :, None]
        im = (im - gray) * fs + gray
        im = np.clip(im, 0, 255)
        if fh != 0.0:
            hsv = cv2.cvtColor(im.astype(np.float32) / 255.0, cv2.COLOR_RGB2HSV)  # H in degrees
            hsv[:, :, 0] = np.mod(hsv[:, :, 0] + np.float32(fh * 360.0), np.float32(360.0))
            im = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * np.float32(255.0)
        out = np.rint(np.clip(im, 0, 255)).astype(np.uint8)
        return _replace(sample, out, sample.mask)

    def __repr__(self) -> str:
        return (f"ColorJitter(brightness={self.brightness}, contrast={self.contrast}, "
                f"saturation={self.saturation}, hue={self.hue}, p={self.p})")


class PaintedMarkings:
    """Paint one or two road-marking bands (white or yellow, worn) across the image.

    A band is a straight strip at a uniform random angle whose width is drawn
    from ``width`` as a fraction of the shorter image side; its edges are
    softened by a small blur and its paint is worn by noise, as on real roads.
    The mask is cleared where the paint covers it. With probability ``1 - p``
    the sample is returned unchanged (the random draws are made either way, so
    later transforms see the same generator state).
    """

    def __init__(self, p: float = 0.3, width: tuple[float, float] = (0.04, 0.2), max_bands: int = 2):
        self.p = _check_prob("p", p)
        lo, hi = float(width[0]), float(width[1])
        if not (0 < lo <= hi <= 1):
            raise InputError(f"width must be (lo, hi) with 0 < lo <= hi <= 1, got {width!r}")
        if max_bands < 1:
            raise InputError(f"max_bands must be >= 1, got {max_bands!r}")
        self.width, self.max_bands = (lo, hi), int(max_bands)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        _check_rng(rng)
        go = rng.random() < self.p
        n = int(rng.integers(1, self.max_bands + 1))
        draws = [(rng.uniform(0, np.pi), rng.uniform(-0.5, 0.5), rng.uniform(*self.width), rng.random() < 0.25,
                  rng.uniform(0.85, 1.0), int(rng.integers(0, 2**31 - 1))) for _ in range(n)]
        if not go:
            return sample
        h, w = sample.mask.shape
        im = sample.image.astype(np.float32)
        mask = sample.mask.copy()
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        side = float(min(h, w))
        for angle, offset, width, yellow, strength, seed in draws:
            # signed distance of each pixel to a line through the image centre shifted by ``offset``
            nx, ny = np.cos(angle), np.sin(angle)
            d = (xx - w / 2) * nx + (yy - h / 2) * ny - offset * side
            band = (np.abs(d) <= width * side / 2).astype(np.float32)
            if not band.any():
                continue
            soft = cv2.GaussianBlur(band, (0, 0), sigmaX=0.8)
            wear = np.random.default_rng(seed).uniform(0.8, 1.0, size=(h, w)).astype(np.float32)
            alpha = (soft * wear * strength)[:, :, None]
            colour = np.array([230, 200, 90] if yellow else [235, 235, 230], np.float32)
            im = im * (1 - alpha) + colour * alpha
            mask &= ~(band > 0.5)
        out = np.ascontiguousarray(np.rint(np.clip(im, 0, 255)).astype(np.uint8))
        return _replace(sample, out, mask)

    def __repr__(self) -> str:
        return f"PaintedMarkings(p={self.p}, width={self.width}, max_bands={self.max_bands})"


class SawCutJoints:
    """Cut one or two straight, thin, dark grooves across the image (slab joints, saw cuts).

    A groove is a straight line at a uniform random angle, ``width`` pixels wide (drawn from the
    range), darker than the surface by a factor drawn from ``darkness``, with a softened edge and a
    little wear along it. The mask is left as it is: a crack a joint crosses is still a crack. With
    probability ``1 - p`` the sample is returned unchanged (the random draws are made either way).
    """

    def __init__(self, p: float = 0.3, width: tuple[float, float] = (2.0, 7.0),
                 darkness: tuple[float, float] = (0.35, 0.7), max_joints: int = 2):
        self.p = _check_prob("p", p)
        lo, hi = float(width[0]), float(width[1])
        if not 0 < lo <= hi <= 64:
            raise InputError(f"width must be (lo, hi) pixels with 0 < lo <= hi <= 64, got {width!r}")
        dlo, dhi = float(darkness[0]), float(darkness[1])
        if not 0 < dlo <= dhi < 1:
            raise InputError(f"darkness must be (lo, hi) with 0 < lo <= hi < 1, got {darkness!r}")
        if max_joints < 1:
            raise InputError(f"max_joints must be >= 1, got {max_joints!r}")
        self.width, self.darkness, self.max_joints = (lo, hi), (dlo, dhi), int(max_joints)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        _check_rng(rng)
        go = rng.random() < self.p
        n = int(rng.integers(1, self.max_joints + 1))
        draws = [(rng.uniform(0, np.pi), rng.uniform(-0.45, 0.45), rng.uniform(*self.width),
                  rng.uniform(*self.darkness), int(rng.integers(0, 2**31 - 1))) for _ in range(n)]
        if not go:
            return sample
        h, w = sample.mask.shape
        im = sample.image.astype(np.float32)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        side = float(min(h, w))
        for angle, offset, width, dark, seed in draws:
            nx, ny = np.cos(angle), np.sin(angle)
            d = (xx - w / 2) * nx + (yy - h / 2) * ny - offset * side
            groove = np.clip(width / 2 + 0.5 - np.abs(d), 0, 1).astype(np.float32)
            if not groove.any():
                continue
            soft = cv2.GaussianBlur(groove, (0, 0), sigmaX=0.7)
            wear = np.random.default_rng(seed).uniform(0.75, 1.0, size=(h, w)).astype(np.float32)
            im = im * (1 - (soft * wear * (1 - dark))[:, :, None])
        out = np.ascontiguousarray(np.rint(np.clip(im, 0, 255)).astype(np.uint8))
        return _replace(sample, out, sample.mask.copy())

    def __repr__(self) -> str:
        return f"SawCutJoints(p={self.p}, width={self.width}, darkness={self.darkness}, max_joints={self.max_joints})"


def default_train_augment(size: int | tuple[int, int] | None = None, markings: float = 0.0) -> Compose:
    """Flips, 90 degree rotations, (when ``size`` is given) scale/crop to ``size``, painted
    markings with probability ``markings`` (0: none) and colour jitter."""
    ts: list = [RandomFlip(), RandomRot90()]
    if size is not None:
        ts.append(RandomScaleCrop(size))
    if markings:
        ts.append(PaintedMarkings(p=markings))
    ts.append(ColorJitter())
    return Compose(ts)


__all__ = [
    "Compose",
    "RandomFlip",
    "RandomRot90",
    "Resize",
    "RandomScaleCrop",
    "ColorJitter",
    "PaintedMarkings",
    "SawCutJoints",
    "default_train_augment",
]
