"""read_image on truncated, bit-flipped, empty, mislabelled and bomb files."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from crackess.data.io import read_image
from crackess.errors import ImageReadError

from . import cases as C


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("imgs")


@settings(max_examples=40, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(C.image_files())
def test_image_file_reads_or_typed_error(work, f):
    name, data, max_pixels = f
    path = work / name
    path.write_bytes(data)
    C.check_read_image(path, max_pixels)


@pytest.fixture(scope="module")
def real_jpeg(data_dir):
    return next((data_dir / "uav_crack_kaggle" / "images").glob("*.jpg")).read_bytes()


@pytest.mark.parametrize("frac", [0.0005, 0.1, 0.5, 0.9, 0.999])
def test_truncated_real_jpeg(work, real_jpeg, frac):
    path = work / "cut.jpg"
    path.write_bytes(real_jpeg[: max(1, int(len(real_jpeg) * frac))])
    assert C.check_read_image(path, None) in ("ImageReadError", "ok")


def test_truncated_png_names_file(work):
    data = C.encode_image(np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8), "PNG")
    path = work / "cut.png"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageReadError, match="cut.png"):
        read_image(path)


@pytest.mark.parametrize("content,what", [(b"", "empty"), (b"hello, not a jpeg\n", "text file")])
def test_empty_and_text(work, content, what):
    path = work / "frame.jpg"
    path.write_bytes(content)
    with pytest.raises(ImageReadError, match=what):
        read_image(path)


def test_png_bomb_refused_before_decoding(work):
    path = work / "bomb.png"
    path.write_bytes(C.png_bomb(50000, 50000))
    assert path.stat().st_size < 1_000_000
    with pytest.raises(ImageReadError, match="decompression bomb|too large"):
        read_image(path)
