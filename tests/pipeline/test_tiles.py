"""Native-scale tiles and sliced detection: grids, tile prompts, the tiled pipeline's contracts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import crackess
from crackess.data.boxes import gt_box_prompts
from crackess.data.io import read_image, read_mask
from crackess.detect import YOLOv8
from crackess.pipeline import Pipeline
from crackess.pipeline.core import detector_tiles
from crackess.pipeline.tiles import frame_tiles, inside_any_box, tile_prompts, tile_starts
from crackess.refine.crops import crop_scale
from crackess.segment import EdgeSAM


@pytest.mark.parametrize("length,tile,overlap", [(448, 256, 32), (1920, 256, 32), (1080, 448, 90), (256, 256, 32),
                                                 (100, 256, 32), (257, 256, 0), (3500, 1024, 128)])
def test_tile_starts_cover_with_overlap(length, tile, overlap):
    starts = tile_starts(length, tile, overlap)
    assert starts[0] == 0 and starts == sorted(starts)
    if length <= tile:
        assert starts == [0]
        return
    assert starts[-1] + tile == length
    gaps = np.diff(starts)
    assert (tile - gaps >= overlap).all()          # neighbours share at least `overlap` pixels
    covered = np.zeros(length, bool)
    for s in starts:
        covered[s:s + tile] = True
    assert covered.all()


def test_tile_starts_refuses_bad_sizes():
    with pytest.raises(ValueError):
        tile_starts(100, 32, 32)
    with pytest.raises(ValueError):
        tile_starts(100, 0, 0)


def test_tile_prompts_are_the_union_of_box_parts():
    tiles = torch.tensor(frame_tiles((200, 300), 100, 0), dtype=torch.float32)      # 2 x 3 tiles
    boxes = torch.tensor([[10., 10, 50, 50], [60, 20, 150, 40], [250, 150, 260, 152]])
    prompts, active = tile_prompts(boxes, tiles)
    assert active.tolist() == [True, True, False, False, False, False]             # box 3 is 2 px high
    assert prompts[0].tolist() == [10, 10, 100, 50]                                # boxes 1 and 2, clipped
    assert prompts[1].tolist() == [100, 20, 150, 40]
    assert prompts[2].tolist() == tiles[2].tolist()                                # inactive: the tile itself
    # a masked-out box row counts for nothing
    p2, a2 = tile_prompts(boxes, tiles, torch.tensor([False, True, True]))
    assert p2[0].tolist() == [60, 20, 100, 40] and a2.tolist()[:2] == [True, True]


def test_inside_any_box_matches_numpy():
    boxes = torch.tensor([[2.5, 1.0, 7.0, 4.0], [0.0, 6.0, 3.0, 10.0]])
    got = inside_any_box(boxes, (10, 12)).numpy()
    want = np.zeros((10, 12), bool)
    ys, xs = np.mgrid[0:10, 0:12] + 0.5
    for x0, y0, x1, y1 in boxes.numpy():
        want |= (xs >= x0) & (xs < x1) & (ys >= y0) & (ys < y1)
    assert np.array_equal(got, want)
    assert not inside_any_box(boxes, (10, 12), torch.tensor([False, False])).any()


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    return EdgeSAM(img_size=128).eval(), YOLOv8(scale="n", nc=1, imgsz=128).eval()


@pytest.fixture(scope="module")
def sample(data_dir):
    stem = (data_dir / "uav_crack_kaggle" / "splits" / "val.txt").read_text().split()[0]
    return (read_image(data_dir / "uav_crack_kaggle" / "images" / f"{stem}.jpg"),
            read_mask(data_dir / "uav_crack_kaggle" / "masks" / f"{stem}.png"))


@pytest.mark.parametrize("points", [0, 4])
def test_tiled_pipeline_contract(models, sample, points, one_thread):
    seg, det = models
    img, gt = sample
    boxes = gt_box_prompts(gt)
    pipe = Pipeline(seg, det, points=points, max_downscale=1.0)
    r = pipe(img, boxes=boxes)
    assert r.mask.shape == gt.shape and r.initial_mask.shape == gt.shape
    assert r.points.shape[1:] == (points, 2) and r.point_labels.shape == r.points.shape[:2]
    # tiles are never shrunk: their side is the model input, so one crop pixel is one image pixel
    segd = pipe.core.segment(torch.from_numpy(img.astype(np.float32)).permute(2, 0, 1)[None],
                             torch.from_numpy(boxes).float())
    assert segd.tiled and torch.allclose(crop_scale(segd.tiles, seg.img_size), torch.ones(len(segd.tiles)))
    # each active tile overlaps a box; points lie inside their tiles
    for (x0, y0, x1, y1), pts, labs in zip(segd.tiles.tolist(), r.points, r.point_labels):
        for (x, y), lab in zip(pts, labs):
            if lab >= 0:
                assert x0 - 1 <= x <= x1 + 1 and y0 - 1 <= y <= y1 + 1
    # background outside every enlarged box
    outside = np.ones_like(gt)
    for x0, y0, x1, y1 in pipe.core.segment(torch.zeros(1, 3, *gt.shape), torch.from_numpy(boxes).float()
                                            ).box_rois.tolist():
        outside[int(y0):int(np.ceil(y1)), int(x0):int(np.ceil(x1))] = False
    assert not (r.mask & outside).any()
    if points == 0:
        assert np.array_equal(r.mask, r.initial_mask)


def test_sliced_detection_of_one_tile_equals_the_whole_frame(models):
    """A frame exactly one detector tile large, at the detector's input size: the sliced path must give
    the letterbox path's boxes (same pixels in, one NMS)."""
    seg, det = models
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (128, 128, 3), dtype=np.uint8)
    x = torch.from_numpy(img.astype(np.float32)).permute(2, 0, 1)[None]
    whole = Pipeline(seg, det, points=0, det_tile=0, conf=0.01, max_boxes=8)
    sliced = Pipeline(seg, det, points=0, det_tile=128, conf=0.01, max_boxes=8)
    with torch.no_grad():
        a, sa, va = whole.core.detect(x)
        b, sb, vb = sliced.core.detect(x)
    assert torch.equal(va, vb) and torch.allclose(a, b, atol=1e-3) and torch.allclose(sa, sb)


@pytest.mark.parametrize("size", [320, 448, 97])
def test_detector_tiles_resized_one_by_one_equal_the_batched_resize(size):
    # an eager frame is an HWC array seen as (1, 3, H, W); a tensor caller may pass NCHW
    rng = np.random.default_rng(0)
    hwc = torch.from_numpy(rng.integers(0, 256, (700, 1000, 3)).astype(np.float32))
    tiles = frame_tiles((700, 1000), 448, 90)
    for image in (hwc.permute(2, 0, 1)[None], hwc.permute(2, 0, 1)[None].contiguous()):
        one = detector_tiles(image, tiles, size, per_tile=True)
        batched = detector_tiles(image, tiles, size, per_tile=False)
        assert one.shape == (len(tiles), 3, size, size) and one.is_contiguous(memory_format=torch.channels_last)
        assert torch.equal(one, batched)
        x0, y0, x1, y1 = tiles[-1]
        if size == 448:
            assert torch.equal(one[-1], image[0, :, y0:y1, x0:x1])


def test_sliced_detection_boxes_are_in_frame_pixels(models):
    seg, det = models
    rng = np.random.default_rng(1)
    img = rng.integers(0, 255, (300, 700, 3), dtype=np.uint8)
    pipe = Pipeline(seg, det, points=0, det_tile=128, conf=0.01, max_boxes=16)
    r = pipe(img)
    assert len(r.boxes) <= 16
    if len(r.boxes):
        assert (r.boxes[:, 0] >= 0).all() and (r.boxes[:, 2] <= 700).all() and (r.boxes[:, 3] <= 300).all()


@pytest.mark.parametrize("bad", [0.1, -1, 100, "2", float("nan")])
def test_bad_max_downscale_is_refused(models, bad):
    seg, det = models
    with pytest.raises(crackess.InputError, match="max_downscale"):
        Pipeline(seg, det, max_downscale=bad)


@pytest.mark.parametrize("bad", [-1, 1.5, True, 10 ** 6])
def test_bad_det_tile_is_refused(models, bad):
    seg, det = models
    with pytest.raises(crackess.InputError, match="det_tile"):
        Pipeline(seg, det, det_tile=bad)


def test_hr_head_must_be_an_hr_head(models):
    seg, det = models
    with pytest.raises(crackess.InputError, match="HRMaskHead"):
        Pipeline(seg, det, hr_head=det)


@pytest.mark.parametrize("hw,tile,res", [((300, 700), 128, 128), ((300, 700), 128, 32), ((90, 60), 128, 128),
                                         ((256, 256), 128, 128)])
def test_windowed_tile_paste_equals_the_general_paste(hw, tile, res):
    """The eager paste touches only each tile's window; the exported graph uses the general
    gather-based paste and the box mask. Both must give the same frame."""
    from crackess.pipeline.tiles import FILL_LOGIT, paste_tiles_windowed
    from crackess.refine.crops import paste_crops_max

    g = torch.Generator().manual_seed(0)
    tiles = torch.tensor(frame_tiles(hw, tile, tile // 8), dtype=torch.float32)
    maps = torch.randn(len(tiles), 1, res, res, generator=g) * 5
    # edges on pixel centres (x.5), past the frame and empty: the centre rule at its boundaries
    rois = torch.tensor([[3.2, 4.7, 50.1, 80.0], [hw[1] * 0.5, 0.0, hw[1] - 0.4, hw[0] * 0.9],
                         [10.5, 0.5, 20.5, 30.5], [-5.0, -5.0, hw[1] + 5.0, 2.0], [7.0, 7.0, 7.0, 9.0]])
    got = paste_tiles_windowed(maps, tiles, tile, hw, rois)
    general = paste_crops_max(maps, tiles, tile, hw, fill=FILL_LOGIT)
    want = torch.where(inside_any_box(rois, hw), general, torch.tensor(FILL_LOGIT))
    assert got.shape == hw and torch.allclose(got, want, atol=1e-5)


# (700, 1300): a 3 x 6 grid whose last row and column overlap the others more, as 2000 x 3500's 9 x 16 one
# does, at a sixtieth of the general paste's cost (tiles x frame pixels)
@pytest.mark.parametrize("hw", [(1080, 1920), (300, 700), (256, 600), (257, 257), (700, 1300)])
def test_static_grid_paste_equals_the_general_paste(hw):
    """The graph pastes a native-scale grid from static slices; it must equal the gather-based
    paste exactly, with tiles left out and logits below the fill value."""
    from crackess.pipeline.tiles import FILL_LOGIT, paste_tile_grid
    from crackess.refine.crops import paste_crops_max

    g = torch.Generator().manual_seed(1)
    grid = frame_tiles(hw, 256, 32)
    maps = torch.randn(len(grid), 1, 256, 256, generator=g) * 15          # many values below FILL_LOGIT
    valid = torch.rand(len(grid), generator=g) > 0.3
    got = paste_tile_grid(maps, grid, hw, valid, fill=FILL_LOGIT)
    want = paste_crops_max(maps, torch.tensor(grid, dtype=torch.float32), 256, hw, valid, fill=FILL_LOGIT)
    assert got is not None and got.shape == hw
    assert torch.equal(got, want)


def test_static_grid_paste_declines_grids_not_at_native_scale():
    from crackess.pipeline.tiles import paste_tile_grid

    grid = frame_tiles((300, 700), 128, 16)
    assert paste_tile_grid(torch.zeros(len(grid), 1, 32, 32), grid, (300, 700)) is None   # 4 px per map px
    small = frame_tiles((90, 60), 128, 16)                                                  # one clipped tile
    assert paste_tile_grid(torch.zeros(1, 1, 128, 128), small, (90, 60)) is None


@pytest.mark.parametrize("hw", [(300, 700), (256, 600), (1080, 1920)])
def test_grid_crops_are_the_sampled_crops(hw):
    """Native-scale tiles are cut with slices; crop_images samples the same pixel centres
    (bilinear, so equal up to its rounding on the 0..255 scale), zeros beyond the frame."""
    from crackess.pipeline.tiles import crop_tile_grid
    from crackess.refine.crops import crop_images

    g = torch.Generator().manual_seed(3)
    img = torch.rand(1, 3, *hw, generator=g) * 255
    grid = frame_tiles(hw, 256, 32)
    got = crop_tile_grid(img, grid, 256)
    want = crop_images(img, torch.tensor(grid, dtype=torch.float32), 256)
    assert got is not None and got.shape == want.shape
    assert (got - want).abs().max() < 0.05
    assert crop_tile_grid(img, frame_tiles(hw, 512, 64), 256) is None       # tiles twice the model side
    with pytest.raises(crackess.InputError, match="one \\(1, C, H, W\\) image"):
        crop_tile_grid(img.expand(2, -1, -1, -1), grid, 256)


def test_inside_any_box_equals_the_union_of_boxes():
    g = torch.Generator().manual_seed(2)
    boxes = torch.rand(9, 4, generator=g) * 400
    boxes[:, 2:] += boxes[:, :2]
    valid = torch.rand(9, generator=g) > 0.4
    ys, xs = torch.arange(500) + 0.5, torch.arange(800) + 0.5
    want = torch.zeros(500, 800, dtype=torch.bool)
    for b, ok in zip(boxes, valid):
        if ok:
            want |= ((ys >= b[1]) & (ys < b[3]))[:, None] & ((xs >= b[0]) & (xs < b[2]))[None]
    assert torch.equal(inside_any_box(boxes, (500, 800), valid), want)
    assert not inside_any_box(boxes[:0], (5, 6)).any()


def test_tiles_in_chunks_equal_tiles_in_one_batch(models, sample, one_thread):
    seg, det = models
    img, gt = sample
    boxes = gt_box_prompts(gt)
    pipe = Pipeline(seg, det, points=4, max_downscale=1.0)
    one = pipe(img, boxes=boxes)
    pipe.core.tile_batch = 3
    chunked = pipe(img, boxes=boxes)
    # batch size may change conv summation order by ~1e-6: compare up to that
    assert (one.mask != chunked.mask).mean() < 1e-4
    assert one.points.shape == chunked.points.shape and (one.point_labels == chunked.point_labels).mean() > 0.95


def test_mask_threshold_trades_pixels_and_is_checked(models, sample, one_thread):
    seg, det = models
    img, gt = sample
    boxes = gt_box_prompts(gt)
    low = Pipeline(seg, det, points=0, mask_threshold=-5.0)(img, boxes=boxes).mask
    mid = Pipeline(seg, det, points=0)(img, boxes=boxes).mask
    high = Pipeline(seg, det, points=0, mask_threshold=5.0)(img, boxes=boxes).mask
    assert (high <= mid).all() and (mid <= low).all()
    for bad in (float("nan"), 25.0, "1", True):
        with pytest.raises(crackess.InputError, match="mask_threshold"):
            Pipeline(seg, det, mask_threshold=bad)


def _head_with_a_correction():
    """A high-resolution head whose (normally zero-initialised) last layer changes the masks."""
    from crackess.segment import HRMaskHead

    torch.manual_seed(1)
    head = HRMaskHead().eval()
    with torch.no_grad():
        for p in head.out.parameters():
            p.normal_(0, 0.05)
    return head


def test_skipping_the_initial_mask_runs_the_head_once_and_keeps_the_final_mask(models, sample, one_thread):
    seg, det = models
    img, gt = sample
    boxes = gt_box_prompts(gt)
    head = _head_with_a_correction()
    calls, images = [], []
    hooks = [head.out.register_forward_hook(lambda m, args, out: calls.append(args[0].shape[0])),
             head.image_branch.register_forward_hook(lambda m, args, out: images.append(args[0].shape[0]))]
    try:
        full = Pipeline(seg, det, points=4, hr_head=head)(img, boxes=boxes)
        n_full, img_full = sum(calls), sum(images)
        calls.clear()
        images.clear()
        fast = Pipeline(seg, det, points=4, hr_head=head, initial_mask=False)(img, boxes=boxes)
        n_fast, img_fast = sum(calls), sum(images)
    finally:
        for h in hooks:
            h.remove()
    assert n_fast * 2 == n_full > 0                  # half the head's fusion batch: refined tiles only
    assert img_full == img_fast == n_fast            # the image branch runs once per tile either way
    assert np.array_equal(fast.mask, full.mask)
    assert np.array_equal(fast.initial_mask, fast.mask)
    assert not np.array_equal(full.initial_mask, full.mask) or full.mask.sum() == 0


def test_the_head_runs_a_few_tiles_at_a_time_on_cpu_with_the_same_masks(models, sample, one_thread):
    """Eager CPU calls run the high-resolution head in small chunks (its activations then stay
    in the cache); the masks are those of one call over all tiles."""
    seg, det = models
    img, gt = sample
    boxes = gt_box_prompts(gt)
    head = _head_with_a_correction()
    sizes: list[int] = []
    hook = head.image_branch.register_forward_hook(lambda m, args, out: sizes.append(args[0].shape[0]))
    try:
        pipe = Pipeline(seg, det, points=4, hr_head=head)
        pipe.core.HEAD_CHUNK_CPU = 10 ** 6
        whole = pipe(img, boxes=boxes)
        n_tiles = sum(sizes)
        sizes.clear()
        pipe.core.HEAD_CHUNK_CPU = 1
        chunked = pipe(img, boxes=boxes)
    finally:
        hook.remove()
    assert n_tiles > 1 and sizes == [1] * n_tiles
    assert (whole.mask != chunked.mask).mean() < 1e-4
    assert (whole.initial_mask != chunked.initial_mask).mean() < 1e-4
