"""Every setting of a :class:`~crackess.Pipeline` except its models, in one frozen record.

A pipeline builds its config once and never changes it; a variant is a new config made with
:func:`dataclasses.replace` (``replace(pipe.config, points=0)``), which runs the same checks.
The export path builds its graph from ``pipe.config`` the same way, so no setting is copied by
hand and none can be forgotten.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import torch

from .._checks import check_mask_threshold, check_point_variant
from ..data.io import MAX_PIXELS
from ..errors import InputError
from ..refine.engines import check_engine
from .precision import PRECISIONS

FALLBACKS = ("initial", "recrop")


def _int_in(name: str, v: Any, lo: int, hi: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise InputError(f"{name} must be an integer in [{lo}, {hi}], got {v!r}")


def _unit(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 0.0 <= v <= 1.0):
        raise InputError(f"{name} must be a number in [0, 1], got {v!r}")


@dataclass(frozen=True)
class PipelineConfig:
    """The settings of a :class:`~crackess.Pipeline` (its arguments, documented there).

    ``fallback=None`` and ``det_tile=None`` mean "choose from the layout and the detector";
    ``Pipeline.config`` holds the values it chose. Every field is checked when the record is
    made, with a :class:`~crackess.InputError` that names the field.

    Example:
        >>> from dataclasses import replace
        >>> cfg = PipelineConfig(points=4, conf=0.3)
        >>> replace(cfg, points=0).points
        0
    """

    points: int = 4
    max_boxes: int = 32
    conf: float = 0.25
    iou: float = 0.7
    det_imgsz: int | None = None
    fixed_kernel: int = 5
    device: str | torch.device = "cpu"
    paste_chunk: int = 8
    min_crack_area: int = 16
    merge_gap: int = 0
    fallback: str | None = None
    max_downscale: float | None = 1.0
    det_tile: int | None = None
    mask_threshold: float = 0.0
    cmrm_engine: str = "auto"
    precision: str = "fp32"
    initial_mask: bool = True
    max_pixels: int = MAX_PIXELS
    fuse_boxes: float = 0.5
    neg_clearance: int = 8

    def __post_init__(self) -> None:
        check_point_variant(self.points)
        _int_in("max_boxes", self.max_boxes, 1, 4096)
        _unit("conf", self.conf)
        _unit("iou", self.iou)
        if self.det_imgsz is not None:
            _int_in("det_imgsz", self.det_imgsz, 32, 8192)
        _int_in("paste_chunk", self.paste_chunk, 1, 4096)
        _int_in("min_crack_area", self.min_crack_area, 0, 2**31 - 1)
        _int_in("merge_gap", self.merge_gap, 0, 1024)
        if self.fallback is not None and self.fallback not in FALLBACKS:
            raise InputError(f"fallback must be one of {FALLBACKS} or None, got {self.fallback!r}")
        md = self.max_downscale
        if md is not None and (isinstance(md, bool) or not isinstance(md, (int, float)) or not 0.25 <= md <= 16):
            raise InputError(f"max_downscale must be a number in [0.25, 16] or None, got {md!r}")
        if self.det_tile is not None:
            _int_in("det_tile (0: whole frame)", self.det_tile, 0, 8192)
        check_mask_threshold(self.mask_threshold)
        check_engine(self.cmrm_engine)
        if not isinstance(self.precision, str) or self.precision not in PRECISIONS:
            raise InputError(f"precision must be one of {', '.join(repr(p) for p in PRECISIONS)}, "
                             f"got {self.precision!r}")
        _int_in("max_pixels", self.max_pixels, 1, 2**40)
        _unit("fuse_boxes (0: off)", self.fuse_boxes)
        _int_in("neg_clearance (0: every CMRM point)", self.neg_clearance, 0, 64)
        if not isinstance(self.initial_mask, bool):
            raise InputError(f"initial_mask must be True or False, got {self.initial_mask!r}")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


__all__ = ["PipelineConfig", "FALLBACKS"]
