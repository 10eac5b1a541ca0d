"""Tile and paste geometry of the pipeline: a frame cut into a fixed grid of tiles, and masks put
back into the frame.

Frames and shapes:

* *full-image pixels* (the original frame): the caller's image ``(1, C, H, W)``, ``(x, y)`` =
  (column, row). Boxes, tiles and tile prompts are ``(K, 4)`` / ``(N, 4)`` XYXY in these pixels,
  a grid is a list of ``(x0, y0, x1, y1)`` Python ints, and every pasted map is ``(H, W)`` logits.
* *tile frame*: pixels of one tile of the grid (:func:`frame_tiles`), origin at its top-left
  corner, at most ``tile`` pixels a side (tiles at the frame's edge are clipped to it).
* *model-input frame*: a tile (or the whole image) resized so its longest side is the
  segmenter's ``S`` and zero-padded at the bottom and right to ``S x S``. Masks there are
  ``(N, 1, R, R)`` logits: ``R = S`` with the high-resolution head, else the decoder's ``S / 4``
  grid (the full image's ``(K, 1, L, L)``, ``L = S / 4``). At native scale (every tile ``S``
  pixels on its longer side) a tile's frame and its model-input frame are the same pixels, one
  for one, so tiles are cut and pasted with static slices.

Neighbouring homes: the full image's model-input size and resize are
:mod:`crackess.segment.transforms` (``model_input_hw``, ``resize_longest_tensor``); boxes into a
tile's model-input frame and the general (sampled) crop and paste are :mod:`crackess.refine.crops`
(a tile is a crop whose ROI is the tile).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..errors import InputError
from ..refine.crops import crop_scale, paste_crops_max
from ..segment.transforms import postprocess_masks

FILL_LOGIT = -20.0  # logit of "certainly background" outside every box


def tile_starts(length: int, tile: int, overlap: int) -> list[int]:
    """Start offsets of tiles of side ``tile`` covering ``[0, length)`` with at least ``overlap``
    pixels shared by neighbours, spread evenly so the last tile ends at ``length``.

    Depends only on sizes, so an exported graph holds a fixed grid. ``length <= tile`` gives one
    tile at 0 (it then extends past the image; crops sample zeros there)."""
    if tile < 1 or not 0 <= overlap < tile:
        raise ValueError(f"need tile >= 1 and 0 <= overlap < tile, got {tile}, {overlap}")
    if length <= tile:
        return [0]
    n = -(-(length - overlap) // (tile - overlap))  # ceil
    n = max(n, 2)
    return [round(i * (length - tile) / (n - 1)) for i in range(n)]


def frame_tiles(image_hw: tuple[int, int], tile: int, overlap: int) -> list[tuple[int, int, int, int]]:
    """The ``(x0, y0, x1, y1)`` tiles of a frame, row-major, original pixels (clipped to the frame)."""
    h, w = image_hw
    return [(x, y, min(x + tile, w), min(y + tile, h))
            for y in tile_starts(h, tile, overlap) for x in tile_starts(w, tile, overlap)]


def tile_prompts(boxes: torch.Tensor, tiles: torch.Tensor, box_valid: torch.Tensor | None = None,
                 min_side: float = 4.0) -> tuple[torch.Tensor, torch.Tensor]:
    """One box prompt per tile: the bounding box of every box's part inside the tile.

    Args:
        boxes: ``(K, 4)`` XYXY original pixels; ``box_valid (K,)`` bool leaves rows out.
        tiles: ``(N, 4)`` XYXY original pixels.
        min_side: a box must overlap a tile by this many pixels on both axes to count.

    Returns:
        ``prompts (N, 4)`` original pixels (the tile itself where nothing overlaps) and
        ``active (N,)`` bool: the tile holds part of some box.
    """
    if boxes.shape[0] == 0:      # no box (eager calls only: a graph always has K rows)
        return tiles.clone(), torch.zeros(tiles.shape[0], dtype=torch.bool, device=tiles.device)
    b, t = boxes[None], tiles[:, None]                                           # (1, K, 4), (N, 1, 4)
    x0 = torch.maximum(b[..., 0], t[..., 0])
    y0 = torch.maximum(b[..., 1], t[..., 1])
    x1 = torch.minimum(b[..., 2], t[..., 2])
    y1 = torch.minimum(b[..., 3], t[..., 3])
    hit = ((x1 - x0) >= min_side) & ((y1 - y0) >= min_side)                      # (N, K)
    if box_valid is not None:
        hit = hit & box_valid[None]
    big = torch.tensor(1e9, dtype=boxes.dtype, device=boxes.device)
    ux0 = torch.where(hit, x0, big).amin(1)
    uy0 = torch.where(hit, y0, big).amin(1)
    ux1 = torch.where(hit, x1, -big).amax(1)
    uy1 = torch.where(hit, y1, -big).amax(1)
    active = hit.any(1)
    union = torch.stack([ux0, uy0, ux1, uy1], 1)
    return torch.where(active[:, None], union, tiles), active


def inside_any_box(boxes: torch.Tensor, image_hw: tuple[int, int], valid: torch.Tensor | None = None
                   ) -> torch.Tensor:
    """``(H, W)`` bool: the pixel centre lies in at least one of the ``(K, 4)`` boxes (original pixels)."""
    h, w = image_hw
    ys = torch.arange(h, device=boxes.device, dtype=boxes.dtype) + 0.5
    xs = torch.arange(w, device=boxes.device, dtype=boxes.dtype) + 0.5
    if boxes.shape[0] == 0:
        return torch.zeros(h, w, dtype=torch.bool, device=boxes.device)
    iy = (ys[None] >= boxes[:, 1:2]) & (ys[None] < boxes[:, 3:4])                    # (K, H)
    ix = (xs[None] >= boxes[:, 0:1]) & (xs[None] < boxes[:, 2:3])                    # (K, W)
    if valid is not None:
        iy = iy & valid[:, None]
    # "some box covers (y, x)" is a count of boxes > 0: one (H, K) @ (K, W) product of 0/1 values
    # (exact) instead of K frame-sized AND/OR passes
    return (iy.float().T @ ix.float()) > 0.5


def paste_full_max(low_res: torch.Tensor, input_hw: tuple[int, int], image_hw: tuple[int, int], img_size: int,
                   valid: torch.Tensor | None = None, chunk: int = 1, fill: float = FILL_LOGIT) -> torch.Tensor:
    """Full-image decoder logits ``(K, 1, L, L)`` -> their maximum in the original frame ``(H, W)``.

    Each box through :func:`~crackess.segment.transforms.postprocess_masks`
    (bilinear to ``img_size``, crop ``input_hw``, bilinear to ``image_hw``),
    ``chunk`` boxes at a time so memory stays ``chunk x H x W``.
    """
    k = low_res.shape[0]
    fill_t = low_res.new_tensor(fill)   # a scalar: a full-size constant would be folded into exported files
    out = fill_t
    for i in range(0, k, chunk):
        m = postprocess_masks(low_res[i:i + chunk], input_hw, image_hw, img_size)[:, 0]
        if valid is not None:
            m = torch.where(valid[i:i + chunk, None, None], m, fill_t)
        out = torch.maximum(out, m.amax(0))
    return out.expand(*image_hw)


def paste_tiles_windowed(maps: torch.Tensor, tiles: torch.Tensor, size: int, image_hw: tuple[int, int],
                         rois: torch.Tensor) -> torch.Tensor:
    """Eager twin of ``paste_crops_max`` + ``inside_any_box`` for tile maps ``(N, 1, R, R)``:
    each tile touches only its own window of the ``(H, W)`` frame, so the cost is the tiles' area,
    not ``N x H x W``. Where a tile is not at scale 1 (a frame smaller than one tile on both
    sides) it falls back to the general paste. Equal to the general form (tested)."""
    h, w = image_hw
    scale = crop_scale(tiles, size) * (maps.shape[-1] / size)          # map px per original px
    if not bool(torch.all(scale == 1)):
        out = paste_crops_max(maps, tiles, size, image_hw, fill=FILL_LOGIT)
        return torch.where(inside_any_box(rois, image_hw), out, out.new_tensor(FILL_LOGIT))
    out = maps.new_full((h, w), FILL_LOGIT)
    for (x0, y0, x1, y1), m in zip(tiles.round().long().tolist(), maps[:, 0]):
        win = out[y0:y1, x0:x1]
        torch.maximum(win, m[: y1 - y0, : x1 - x0], out=win)
    inside = torch.zeros(h, w, dtype=torch.bool, device=maps.device)
    # the window bounds are found on the host (pixel centres in the ROIs' dtype), whatever the
    # device: a handful of searches, and no device round trip per ROI
    ys = torch.arange(h, dtype=rois.dtype) + 0.5
    xs = torch.arange(w, dtype=rois.dtype) + 0.5
    host = rois.detach().cpu()
    rows = torch.searchsorted(ys, host[:, [1, 3]].contiguous()).tolist()
    cols = torch.searchsorted(xs, host[:, [0, 2]].contiguous()).tolist()
    for (r0, r1), (c0, c1) in zip(rows, cols):
        # the pixels whose centres lie in the box: the same rule as inside_any_box
        inside[r0:r1, c0:c1] = True
    return torch.where(inside, out, out.new_tensor(FILL_LOGIT))


def grid_at_native_scale(grid: list[tuple[int, int, int, int]], size: int) -> bool:
    """Every tile of ``grid`` is ``size`` pixels on its longer side: its crop and its map are the
    frame's pixels one for one (the tiles of :func:`frame_tiles` when the tile is the model side)."""
    return bool(grid) and all(max(x1 - x0, y1 - y0) == size for x0, y0, x1, y1 in grid)


def crop_tile_grid(image: torch.Tensor, grid: list[tuple[int, int, int, int]], size: int) -> torch.Tensor | None:
    """The crops of a fixed tile grid at native scale: ``(1, C, H, W)`` -> ``(N, C, size, size)``.

    Each tile's window is cut with a static slice and zero-padded to ``size`` at the bottom and
    right, which is what :func:`~crackess.refine.crops.crop_images` samples for such a tile
    (equal up to its bilinear rounding, tested), without a sampling grid or GridSample.
    ``None`` when some tile is not ``size`` pixels on its longer side.
    """
    if image.dim() != 4 or image.shape[0] != 1:
        raise InputError(f"crop_tile_grid expects one (1, C, H, W) image, got {tuple(image.shape)}")
    if not grid_at_native_scale(grid, size):
        return None
    return torch.stack([F.pad(image[0, :, y0:y1, x0:x1], (0, size - (x1 - x0), 0, size - (y1 - y0)))
                        for x0, y0, x1, y1 in grid])


def _assemble(spans: list[tuple[int, int, torch.Tensor]], length: int, dim: int) -> torch.Tensor | None:
    """Pieces ``(a, b, t)`` covering ``[a, b)`` along ``dim`` -> their maximum over ``[0, length)``,
    built from static slices: one ``Max`` where pieces overlap, one ``Concat`` for the whole.
    ``None`` where some interval is covered by no piece."""
    cuts = sorted({0, length, *(a for a, _, _ in spans), *(b for _, b, _ in spans)})
    parts = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        cover = [t.narrow(dim, a - ta, b - a) for ta, tb, t in spans if ta <= a and b <= tb]
        if not cover:
            return None
        piece = cover[0]
        for c in cover[1:]:
            piece = torch.maximum(piece, c)
        parts.append(piece)
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim)


def paste_tile_grid(maps: torch.Tensor, grid: list[tuple[int, int, int, int]], image_hw: tuple[int, int],
                    valid: torch.Tensor | None = None, fill: float = FILL_LOGIT) -> torch.Tensor | None:
    """The maximum of tile maps ``(N, 1, R, R)`` over a fixed grid at native scale -> ``(H, W)``.

    ``grid`` holds the tiles' ``(x0, y0, x1, y1)`` as Python ints (:func:`frame_tiles`), each at
    most ``R`` a side, so each tile's map covers its window pixel for pixel. Equal to
    :func:`~crackess.refine.crops.paste_crops_max` on such a grid (tested), but made of static
    slices, ``Max`` and ``Concat``: row bands first, then the frame, O(H x W) in all instead of
    two frame-sized gathers per tile. Rows with ``valid`` false give ``fill``. Returns ``None``
    when the grid is not at native scale or leaves a gap (callers then use the general paste).
    """
    h, w = image_hw
    if not grid_at_native_scale(grid, maps.shape[-1]):
        return None
    fill_t = maps.new_tensor(fill)
    m = torch.maximum(maps[:, 0], fill_t)           # the general paste starts from fill, so nothing ends below it
    if valid is not None:
        m = torch.where(valid[:, None, None], m, fill_t)
    bands: dict[tuple[int, int], list[tuple[int, int, torch.Tensor]]] = {}
    for i, (x0, y0, x1, y1) in enumerate(grid):
        bands.setdefault((y0, y1), []).append((x0, x1, m[i, : y1 - y0, : x1 - x0]))
    rows = []
    for (y0, y1), spans in bands.items():
        band = _assemble(spans, w, 1)
        if band is None:
            return None
        rows.append((y0, y1, band))
    return _assemble(rows, h, 0)


__all__ = ["FILL_LOGIT", "tile_starts", "frame_tiles", "tile_prompts", "inside_any_box", "paste_full_max",
           "paste_tiles_windowed", "grid_at_native_scale", "crop_tile_grid", "paste_tile_grid"]
