"""The item every crackess dataset yields."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass
class Sample:
    """One image with its crack mask.

    Attributes:
        image: ``(H, W, 3)`` uint8 RGB, C-contiguous.
        mask: ``(H, W)`` bool, True = crack, in the same pixel frame as ``image``.
        stem: file name without extension, unique within its dataset split.
        source: where it came from, ``"<dataset>"`` or ``"<dataset>:<split>"``.
        ignore: ``(H, W)`` bool or None; True marks pixels that are neither crack nor
            background (regions labelled as areas, such as alligator-crack networks) and
            are left out of every loss and box target. Geometric transforms move it with
            the mask.

    Construction checks the shapes and dtypes and raises :class:`InputError`.
    """

    image: np.ndarray
    mask: np.ndarray
    stem: str
    source: str
    ignore: np.ndarray | None = None

    def __post_init__(self) -> None:
        im, m = self.image, self.mask
        if not isinstance(im, np.ndarray) or im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
            raise InputError(f"Sample.image must be (H, W, 3) uint8, got {_desc(im)}")
        if not isinstance(m, np.ndarray) or m.ndim != 2 or m.dtype != bool:
            raise InputError(f"Sample.mask must be (H, W) bool, got {_desc(m)}")
        if im.shape[:2] != m.shape:
            raise InputError(f"Sample {self.stem!r}: image {im.shape[:2]} and mask {m.shape} differ in size")
        ig = self.ignore
        if ig is not None:
            if not isinstance(ig, np.ndarray) or ig.dtype != bool or ig.shape != m.shape:
                raise InputError(f"Sample {self.stem!r}: ignore must be (H, W) bool like the mask {m.shape}, "
                                 f"got {_desc(ig)}")

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)``."""
        return self.mask.shape


def _desc(a: object) -> str:
    if isinstance(a, np.ndarray):
        return f"shape {tuple(a.shape)}, dtype {a.dtype}"
    return type(a).__name__


__all__ = ["Sample"]
