"""What the caller has set around a call never reaches the pipeline's results: torch defaults,
autocast, numpy scalar types, odd tensor layouts, and settings no machine can run."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import crackess
from crackess import CheckpointError, ImageError, InputError, Pipeline
from crackess.data.io import read_image
from crackess.pipeline.chain import WEIGHTS_DIR

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "uav_crack.jpg"


@pytest.fixture(scope="module")
def image():
    return read_image(EXAMPLE)


@pytest.fixture(scope="module")
def pipe():
    return Pipeline.from_pretrained(points=0)


@pytest.fixture(scope="module")
def ref(pipe, image):
    r = pipe(image)
    assert r.mask.any()
    return r


def test_a_float64_default_dtype_builds_and_runs_the_same_pipeline(image, ref, one_thread):
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        r = Pipeline.from_pretrained(points=0)(image)
        assert torch.get_default_dtype() == torch.float64          # the caller's setting is given back
    finally:
        torch.set_default_dtype(old)
    assert np.array_equal(r.mask, ref.mask)


def test_a_meta_default_device_does_not_empty_the_result(pipe, image, ref, one_thread):
    torch.set_default_device("meta")
    try:
        r = pipe(image)
    finally:
        torch.set_default_device(None)
    # the boxes to float rounding: the reference may have run on another thread count
    assert np.array_equal(r.mask, ref.mask) and np.allclose(r.boxes, ref.boxes, atol=1e-3), (r.boxes, ref.boxes)


def test_the_callers_autocast_does_not_change_an_fp32_pipeline(pipe, image, ref, one_thread):
    with torch.autocast("cpu", dtype=torch.bfloat16):
        r = pipe(image)
    assert pipe.config.precision == "fp32" and np.array_equal(r.mask, ref.mask)


def test_numpy_scalar_scales_are_plain_floats_in_the_result(pipe, image):
    for v in (np.float32(0.5), np.int64(1)):
        r = pipe(image, mm_per_px=v)
        assert type(r.mm_per_px) is float
        r.to_json()


def test_half_precision_tensors_are_read_and_odd_layouts_refused(pipe, image, ref):
    t = torch.from_numpy(image.copy()).permute(2, 0, 1)
    assert np.array_equal(pipe(t.to(torch.bfloat16)).mask, ref.mask)   # 0..255 integers are exact in bf16
    for bad in (t.float().to_sparse(), torch.empty(3, 8, 8, device="meta")):
        with pytest.raises(ImageError, match="dense real tensors"):
            pipe(bad)


@pytest.mark.parametrize("tile", [1, 8, 16, 31])
def test_detector_tiles_below_its_stride_are_refused(tile):
    with pytest.raises(InputError, match="det_tile"):
        crackess.PipelineConfig(det_tile=tile)


@pytest.mark.slow
def test_many_detector_tiles_run_in_chunks(pipe, image, one_thread):
    small = pipe.with_config(det_tile=32, det_overlap=0.0)
    tiles = small.core.det_tile_grid(image.shape[:2])
    assert len(tiles) > small.core.DET_CHUNK
    seen = []
    hook = small.core.detector.register_forward_pre_hook(lambda _m, args: seen.append(args[0].shape[0]))
    try:
        small(image)
    finally:
        hook.remove()
    assert max(seen) <= small.core.DET_CHUNK and sum(seen) == len(tiles)


def test_a_weights_folder_without_the_head_is_refused(tmp_path):
    for name in ("detector.pt", "segmenter.pt"):
        shutil.copy(WEIGHTS_DIR / name, tmp_path / name)
    with pytest.raises(CheckpointError, match="hr_head.pt"):
        Pipeline.from_pretrained(weights_dir=tmp_path)


def test_a_path_is_read_as_the_cli_reads_it(pipe, ref, tmp_path):
    assert np.array_equal(pipe(str(EXAMPLE)).mask, ref.mask) and np.array_equal(pipe(EXAMPLE).mask, ref.mask)
    assert len(pipe([EXAMPLE, EXAMPLE])) == 2
    with pytest.raises(crackess.ImageReadError, match="nope.jpg"):
        pipe(tmp_path / "nope.jpg")


def test_an_ndarray_subclass_is_read_as_its_data(pipe, image):
    grey = image[..., 1].copy()
    want = pipe(grey).mask
    assert np.array_equal(pipe(np.matrix(grey)).mask, want)          # scipy's .todense() returns one
