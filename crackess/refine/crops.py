"""Regions of interest for CMRM: enlarge boxes, cut crops, move masks between frames.

Frames (see ``docs/architecture.md``): *original* pixels of the full image;
the *model frame* of an image or crop (longest side resized to ``S``,
padded bottom/right to ``S x S``); its *low-res frame* (``S / 4`` square,
the decoder's mask grid). Everything here is tensor code with static
shapes: crops are sampled with ``grid_sample`` (bilinear, zero padding).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

ENLARGE = 0.2  # the paper's ROI: the box enlarged by 20 %


def enlarge_boxes(boxes: torch.Tensor, image_hw: tuple[int, int], factor: float = ENLARGE,
                  min_side: float = 8.0) -> torch.Tensor:
    """``(K, 4)`` XYXY boxes -> ROIs whose width and height grow by ``factor`` about the centre.

    ROIs are clipped to the image and kept at least ``min_side`` pixels on
    each side, so a degenerate box still gives a crop.
    """
    h, w = image_hw
    cx, cy = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
    bw = ((boxes[:, 2] - boxes[:, 0]) * (1 + factor)).clamp(min=min_side)
    bh = ((boxes[:, 3] - boxes[:, 1]) * (1 + factor)).clamp(min=min_side)
    x0 = (cx - bw / 2).clamp(0, w)
    y0 = (cy - bh / 2).clamp(0, h)
    x1 = (cx + bw / 2).clamp(0, w)
    y1 = (cy + bh / 2).clamp(0, h)
    # keep min_side after clipping by pushing the other edge inwards
    x0 = torch.minimum(x0, (x1 - min_side).clamp(min=0))
    y0 = torch.minimum(y0, (y1 - min_side).clamp(min=0))
    x1 = torch.maximum(x1, (x0 + min_side).clamp(max=w))
    y1 = torch.maximum(y1, (y0 + min_side).clamp(max=h))
    return torch.stack([x0, y0, x1, y1], dim=1)


def crop_scale(rois: torch.Tensor, size: int) -> torch.Tensor:
    """``(K,)`` model pixels per original pixel of each crop (longest ROI side -> ``size``)."""
    side = torch.maximum(rois[:, 2] - rois[:, 0], rois[:, 3] - rois[:, 1])
    return size / side


def _grid(rois: torch.Tensor, size: int, out: int, src_hw: tuple[int, int], src_scale: float | torch.Tensor = 1.0):
    """Sampling grid: output pixel (i, j) of a crop's ``out x out`` grid over its model frame
    (``size`` px) -> normalised coordinates in a source image whose pixels are
    ``src_scale`` source pixels per original pixel."""
    k = rois.shape[0]
    s = crop_scale(rois, size)                              # model px per original px
    cell = size / out                                       # model px per output pixel
    t = (torch.arange(out, device=rois.device).float() + 0.5) * cell  # model-frame centres
    # original coordinates of those centres
    ox = rois[:, 0:1] + t[None] / s[:, None]                # (K, out)
    oy = rois[:, 1:2] + t[None] / s[:, None]
    sx = ox * src_scale
    sy = oy * src_scale
    hs, ws = src_hw
    gx = 2 * sx / ws - 1
    gy = 2 * sy / hs - 1
    # Crop pixels beyond the ROI (the model-frame padding) sample far outside the source -> 0.
    # One far coordinate is enough for that, so the rule is applied per row and per column,
    # before the expansion: an (out x out x 2) select per crop costs ONNX Runtime more than the
    # sampling itself.
    inside_x = (t[None] / s[:, None]) <= (rois[:, 2:3] - rois[:, 0:1])
    inside_y = (t[None] / s[:, None]) <= (rois[:, 3:4] - rois[:, 1:2])
    far = torch.tensor(4.0, device=rois.device)
    gx = torch.where(inside_x, gx, far)
    gy = torch.where(inside_y, gy, far)
    return torch.stack([gx[:, None, :].expand(k, out, out), gy[:, :, None].expand(k, out, out)], dim=-1)


def crop_images(image: torch.Tensor, rois: torch.Tensor, size: int) -> torch.Tensor:
    """Cut ``K`` crops out of a ``(1, 3, H, W)`` RGB 0..255 image -> ``(K, 3, size, size)``.

    Each ROI is resized so its longest side is ``size`` and sits top-left;
    the rest is 0 (callers pad with the model's mean colour by normalising
    afterwards and masking, see :func:`crop_valid_mask`).
    """
    return _sample_stacked(image, _grid(rois, size, size, (int(image.shape[-2]), int(image.shape[-1]))), "bilinear")


def _sample_stacked(image: torch.Tensor, grid: torch.Tensor, mode: str) -> torch.Tensor:
    """Sample ``K`` grids ``(K, h, w, 2)`` from one ``(1, C, H, W)`` image -> ``(K, C, h, w)``.

    The grids are stacked into one tall grid of batch 1 instead of expanding
    the image to ``K`` copies: an exported graph would materialise those
    copies (``K x C x H x W`` floats, hundreds of MB for a 3500 x 2000 frame).
    """
    k, h, w, _ = grid.shape
    out = F.grid_sample(image, grid.reshape(1, k * h, w, 2), mode=mode, padding_mode="zeros", align_corners=False)
    return out.reshape(image.shape[1], k, h, w).transpose(0, 1)


def crop_valid_mask(rois: torch.Tensor, size: int, out: int | None = None) -> torch.Tensor:
    """``(K, 1, out, out)`` 1 where the crop's grid lies inside its ROI, 0 in the padding."""
    out = out or size
    s = crop_scale(rois, size)
    t = (torch.arange(out, device=rois.device).float() + 0.5) * (size / out)
    ix = (t[None] / s[:, None]) <= (rois[:, 2:3] - rois[:, 0:1])
    iy = (t[None] / s[:, None]) <= (rois[:, 3:4] - rois[:, 1:2])
    return (iy[:, :, None] & ix[:, None, :]).float()[:, None]


def boxes_to_crop_frame(boxes: torch.Tensor, rois: torch.Tensor, size: int) -> torch.Tensor:
    """``(K, 4)`` original-pixel boxes -> each crop's model frame."""
    s = crop_scale(rois, size)[:, None]
    off = torch.cat([rois[:, :2], rois[:, :2]], dim=1)
    return (boxes - off) * s


def sample_into_crops(full: torch.Tensor, rois: torch.Tensor, size: int, out: int, src_scale: float,
                      fill: float = 0.0, mode: str = "bilinear") -> torch.Tensor:
    """Map a ``(1, C, h, w)`` map of the full image (or ``(K, C, h, w)``, one per crop) into every
    crop's ``out x out`` grid.

    ``src_scale``: map pixels per original pixel (e.g. ``256 / 1024 * s_full``
    for the full image's low-res logits). Outside the map or the ROI the
    result is ``fill`` (use a negative logit for masks).
    """
    grid = _grid(rois, size, out, (int(full.shape[-2]), int(full.shape[-1])), src_scale)
    if full.shape[0] == 1:
        # (also for one ROI: a traced graph must not depend on how many ROIs it was traced with)
        return _sample_stacked(full - fill, grid, mode) + fill
    vals = F.grid_sample(full - fill, grid, mode=mode, padding_mode="zeros", align_corners=False)
    return vals + fill


def _bilinear_taps(centres: torch.Tensor, length: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bilinear taps (``align_corners=False``, border clamp) of sample positions ``centres`` given in
    source pixels (pixel ``j`` covers ``[j, j + 1)``): ``(lo, hi, frac)`` with ``lo, hi`` int64."""
    u = (centres - 0.5).clamp(0, length - 1)
    lo = u.floor().clamp(max=length - 1)
    frac = u - lo
    lo = lo.long()
    hi = (lo + 1).clamp(max=length - 1)
    return lo, hi, frac


def paste_crops_max(crop_maps: torch.Tensor, rois: torch.Tensor, size: int, image_hw: tuple[int, int],
                    valid: torch.Tensor | None = None, fill: float = -20.0) -> torch.Tensor:
    """Paste ``(K, 1, L, L)`` crop logits into the original frame and take their maximum -> ``(H, W)``.

    Equal to pasting each crop with a sampling grid and taking the maximum (tests/refine/graphs.py) but O(H x W) per crop and
    without a sampling grid: the crop frames are axis-aligned, so bilinear
    interpolation is separable into two 1-D gathers (rows, then columns).
    ``valid (K,)`` bool leaves out unused rows (fixed-K exported graphs).
    Pixels outside every ROI get ``fill``.
    """
    h, w = image_hw
    k, _, low, _ = crop_maps.shape
    s = crop_scale(rois, size) * (low / size)               # low-res px per original px
    ys = torch.arange(h, device=rois.device).float() + 0.5
    xs = torch.arange(w, device=rois.device).float() + 0.5
    # Scalars, not (H, W) planes: an exporter folds a full-size constant into the file once per box.
    fill_t = crop_maps.new_tensor(fill)
    out = fill_t
    for i in range(k):
        y0, y1, fy = _bilinear_taps((ys - rois[i, 1]) * s[i], low)
        x0, x1, fx = _bilinear_taps((xs - rois[i, 0]) * s[i], low)
        c = crop_maps[i, 0]
        rows = c.index_select(0, y0) * (1 - fy)[:, None] + c.index_select(0, y1) * fy[:, None]     # (H, L)
        vals = rows.index_select(1, x0) * (1 - fx)[None] + rows.index_select(1, x1) * fx[None]   # (H, W)
        inside_y = (ys >= rois[i, 1]) & (ys < rois[i, 3])
        inside_x = (xs >= rois[i, 0]) & (xs < rois[i, 2])
        if valid is not None:
            inside_x = inside_x & valid[i]
        # Two 1-D masks, never their (H, W) product: with fixed tiles as ROIs an exporter would fold
        # that product into one frame-sized constant per tile (95 MB for a 1920 x 1080 grid).
        vals = torch.where(inside_y[:, None], torch.where(inside_x[None, :], vals, fill_t), fill_t)
        out = torch.maximum(out, vals)
    return out.expand(h, w)


__all__ = ["ENLARGE", "paste_crops_max", "enlarge_boxes", "crop_scale", "crop_images", "crop_valid_mask", "boxes_to_crop_frame",
           "sample_into_crops"]
