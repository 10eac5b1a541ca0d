"""crackess.data.io: reading files, converting arrays, writing PNGs atomically."""

from __future__ import annotations

import csv
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from crackess.errors import ImageError, ImageReadError, InputError, OutputError
from crackess.data.io import MAX_PIXELS, as_bool_mask, as_rgb_uint8, image_size, read_image, read_mask, write_png_atomic

SETS = ["crack500_448", "uav_crack_kaggle", "uav75", "crackforest_cfd"]


def _first_stem(set_dir: Path) -> str:
    return sorted(p.stem for p in (set_dir / "images").iterdir())[0]


# ---------------------------------------------------------------- real files

@pytest.mark.parametrize("name", SETS)
def test_real_image_and_mask(data_dir, name):
    d = data_dir / name
    stem = _first_stem(d)
    img = read_image(d / "images" / f"{stem}.jpg")
    mask = read_mask(d / "masks" / f"{stem}.png")
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and img.flags.c_contiguous
    assert mask.dtype == bool and mask.shape == img.shape[:2]
    assert mask.any()
    # Same pixels as OpenCV's decoder (JPEG decoders may differ by a grey level or two).
    ref = cv2.cvtColor(cv2.imread(str(d / "images" / f"{stem}.jpg")), cv2.COLOR_BGR2RGB)
    assert np.abs(img.astype(int) - ref).mean() < 1.0
    assert image_size(d / "images" / f"{stem}.jpg") == (img.shape[1], img.shape[0])


def test_mask_pixel_counts_match_metadata(data_dir):
    d = data_dir / "crack500_448"
    with open(d / "metadata.csv", newline="") as f:
        rows = list(csv.DictReader(f))[:20]
    for row in rows:
        assert int(read_mask(d / "masks" / f"{row['stem']}.png").sum()) == int(row["crack_px"])


# ---------------------------------------------------------------- conversions

def test_grayscale_file_is_replicated(tmp_path):
    g = np.arange(60, dtype=np.uint8).reshape(6, 10)
    Image.fromarray(g, "L").save(tmp_path / "g.png")
    img = read_image(tmp_path / "g.png")
    assert img.shape == (6, 10, 3)
    assert (img == g[:, :, None]).all()


def test_rgba_file_drops_alpha(tmp_path):
    a = np.random.default_rng(0).integers(0, 256, (5, 7, 4), dtype=np.uint8)
    a[..., 3] = 0  # fully transparent: colour must still come through unchanged
    Image.fromarray(a, "RGBA").save(tmp_path / "a.png")
    assert (read_image(tmp_path / "a.png") == a[..., :3]).all()


def test_16bit_gray_and_colour_are_scaled(tmp_path):
    v = np.array([[0, 257, 65535, 128, 32767, 40000]], np.uint16)
    cv2.imwrite(str(tmp_path / "g16.png"), v)
    want = np.round(v.astype(np.float64) * 255 / 65535).astype(np.uint8)
    assert (read_image(tmp_path / "g16.png")[..., 0] == want).all()
    rgb = np.stack([v, v[:, ::-1], np.full_like(v, 65535)], axis=2)
    cv2.imwrite(str(tmp_path / "c16.png"), rgb[..., ::-1])  # OpenCV writes BGR
    got = read_image(tmp_path / "c16.png")
    want_rgb = np.round(rgb.astype(np.float64) * 255 / 65535).astype(np.uint8)
    assert (got == want_rgb).all()


def test_palette_and_bilevel_files(tmp_path):
    p = Image.new("P", (4, 3))
    p.putpalette([0, 0, 0, 255, 0, 0] + [0] * 762)
    p.putpixel((1, 1), 1)
    p.save(tmp_path / "p.png")
    img = read_image(tmp_path / "p.png")
    assert tuple(img[1, 1]) == (255, 0, 0) and tuple(img[0, 0]) == (0, 0, 0)
    b = Image.new("1", (4, 3))
    b.putpixel((2, 0), 1)
    b.save(tmp_path / "b.png")
    assert read_image(tmp_path / "b.png")[0, 2].tolist() == [255, 255, 255]
    assert read_mask(tmp_path / "b.png").sum() == 1


def test_mask_rules(tmp_path):
    m = np.zeros((4, 5), np.uint8)
    m[1, 1:3] = 1
    Image.fromarray(m).save(tmp_path / "01.png")
    assert read_mask(tmp_path / "01.png").sum() == 2  # 0/1 label map
    soft = np.array([[0, 127, 128, 255]], np.uint8)
    Image.fromarray(soft).save(tmp_path / "soft.png")
    assert read_mask(tmp_path / "soft.png").tolist() == [[False, False, True, True]]
    red = np.zeros((2, 2, 3), np.uint8)
    red[0, 0] = (255, 0, 0)
    Image.fromarray(red).save(tmp_path / "red.png")
    assert read_mask(tmp_path / "red.png").tolist() == [[True, False], [False, False]]
    alpha_only = np.zeros((2, 2, 4), np.uint8)
    alpha_only[1, 0, 3] = 255
    Image.fromarray(alpha_only, "RGBA").save(tmp_path / "alpha.png")
    assert read_mask(tmp_path / "alpha.png").tolist() == [[False, False], [True, False]]
    white_on_opaque = np.full((2, 2, 4), 255, np.uint8)
    white_on_opaque[0, :, :3] = 0
    Image.fromarray(white_on_opaque, "RGBA").save(tmp_path / "rgba.png")
    assert read_mask(tmp_path / "rgba.png").tolist() == [[False, False], [True, True]]
    cv2.imwrite(str(tmp_path / "m16.png"), np.array([[0, 65535, 30000]], np.uint16))
    assert read_mask(tmp_path / "m16.png").tolist() == [[False, True, False]]
    jpg = np.zeros((16, 16), np.uint8)
    jpg[4:12, 6:9] = 255
    Image.fromarray(jpg).save(tmp_path / "m.jpg", quality=90)
    assert (read_mask(tmp_path / "m.jpg") == (jpg > 0)).mean() > 0.98


# ---------------------------------------------------------------- bad files

def _png_header_only(w: int, h: int) -> bytes:
    def chunk(t: bytes, d: bytes) -> bytes:
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def test_missing_empty_directory_and_type(tmp_path):
    with pytest.raises(ImageReadError, match="not found"):
        read_image(tmp_path / "nope.jpg")
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(ImageReadError, match="0 bytes"):
        read_image(tmp_path / "empty.jpg")
    with pytest.raises(ImageReadError, match="directory"):
        read_image(tmp_path)
    with pytest.raises(ImageReadError, match="str or os.PathLike"):
        read_image(123)
    with pytest.raises(ImageReadError, match="not found"):
        read_mask(tmp_path / "nope.png")


def test_text_named_jpg(tmp_path):
    (tmp_path / "notes.jpg").write_text("this is not an image\n")
    with pytest.raises(ImageReadError, match="text file"):
        read_image(tmp_path / "notes.jpg")
    (tmp_path / "junk.png").write_bytes(bytes(range(256)) * 4)
    with pytest.raises(ImageReadError, match="not a recognised image"):
        read_image(tmp_path / "junk.png")


def test_truncated_jpeg_and_png(data_dir, tmp_path):
    d = data_dir / "uav75"
    stem = _first_stem(d)
    data = (d / "images" / f"{stem}.jpg").read_bytes()
    (tmp_path / "t.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageReadError, match="truncated"):
        read_image(tmp_path / "t.jpg")
    png = (d / "masks" / f"{stem}.png").read_bytes()
    (tmp_path / "t.png").write_bytes(png[: len(png) // 2])
    with pytest.raises(ImageReadError, match="corrupt or truncated"):
        read_mask(tmp_path / "t.png")


def test_decompression_bomb_refused_before_decoding(tmp_path):
    # 13000 x 12000 = 156 MP: above our limit, below Pillow's own hard refusal.
    (tmp_path / "bomb.png").write_bytes(_png_header_only(13000, 12000))
    with pytest.raises(ImageReadError, match="above the limit"):
        read_image(tmp_path / "bomb.png")
    (tmp_path / "huge.png").write_bytes(_png_header_only(40000, 40000))
    with pytest.raises(ImageReadError, match="too large"):
        read_image(tmp_path / "huge.png")
    # The limit is a parameter: a small one refuses a normal image.
    Image.fromarray(np.zeros((20, 20), np.uint8)).save(tmp_path / "ok.png")
    with pytest.raises(ImageReadError, match="above the limit"):
        read_image(tmp_path / "ok.png", max_pixels=399)
    assert read_image(tmp_path / "ok.png", max_pixels=400).shape == (20, 20, 3)
    assert MAX_PIXELS >= 3500 * 2000


# ---------------------------------------------------------------- as_rgb_uint8

def test_as_rgb_uint8_shapes_and_dtypes():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (4, 5, 3), dtype=np.uint8)
    assert as_rgb_uint8(rgb) is rgb  # no copy when nothing changes
    assert (as_rgb_uint8(rgb[..., 0]) == rgb[..., :1]).all()
    assert as_rgb_uint8(rgb[..., :1]).shape == (4, 5, 3)
    rgba = np.concatenate([rgb, np.zeros((4, 5, 1), np.uint8)], axis=2)
    assert (as_rgb_uint8(rgba) == rgb).all()
    assert as_rgb_uint8(np.array([[True, False]]))[0].tolist() == [[255] * 3, [0] * 3]
    assert as_rgb_uint8(np.array([[0, 65535]], np.uint16))[0, :, 0].tolist() == [0, 255]
    assert as_rgb_uint8(np.array([[0, 200]], np.int64))[0, :, 0].tolist() == [0, 200]
    f = np.array([[0.0, 127.6, 255.0, 255.3]], np.float32)
    assert as_rgb_uint8(f)[0, :, 0].tolist() == [0, 128, 255, 255]
    assert as_rgb_uint8(torch.zeros(3, 4, 3, dtype=torch.uint8)).shape == (3, 4, 3)
    assert as_rgb_uint8(rgb[:, ::-1]).flags.c_contiguous
    assert as_rgb_uint8(np.zeros((1, 1), np.uint8)).shape == (1, 1, 3)


@pytest.mark.parametrize(
    "array, match",
    [
        (np.zeros((0, 5, 3), np.uint8), "empty"),
        (np.zeros((5,), np.uint8), "2 or 3 dimensions"),
        (np.zeros((2, 5, 5, 3), np.uint8), "2 or 3 dimensions"),
        (np.zeros((3, 8, 8), np.uint8), "channel-first"),
        (np.zeros((8, 8, 5), np.uint8), "1, 2, 3 or 4 channels"),
        (np.array([[0.0, np.nan]]), "1 NaN"),
        (np.array([[0.0, np.inf]]), "1 Inf"),
        (np.array([[0.0, 0.7]]), "0..1 image"),
        (np.array([[-3.0, 100.0]]), r"\[0, 255\]"),
        (np.array([[0.0, 300.0]]), r"\[0, 255\]"),
        (np.array([[-1, 5]], np.int16), r"\[0, 255\]"),
        (np.array([[1 + 2j]]), "unsupported dtype"),
        ([[1, 2, 3]], "numpy array"),
    ],
)
def test_as_rgb_uint8_refuses(array, match):
    with pytest.raises(ImageError, match=match):
        as_rgb_uint8(array)


def test_gray_alpha_and_big_endian_arrays_mean_what_they_hold():
    la = np.stack([np.array([[10, 200]], np.uint8), np.array([[0, 255]], np.uint8)], -1)    # (1, 2, 2)
    assert as_rgb_uint8(la).tolist() == [[[10, 10, 10], [200, 200, 200]]]
    little = np.array([[0, 257, 65535]], "<u2")
    big = little.astype(">u2")
    assert as_rgb_uint8(big).tolist() == as_rgb_uint8(little).tolist() == [[[0] * 3, [1] * 3, [255] * 3]]
    assert as_rgb_uint8(np.array([[3, 200]], ">i4")).tolist() == [[[3] * 3, [200] * 3]]
    assert as_bool_mask(np.array([[0, 256]], ">u2")).tolist() == [[False, True]]


def test_gray_alpha_png_and_multi_page_files(tmp_path):
    from PIL import Image

    la = np.zeros((6, 7, 2), np.uint8)
    la[..., 0] = 90
    la[..., 1] = 255
    Image.fromarray(la, "LA").save(tmp_path / "la.png")
    assert (read_image(tmp_path / "la.png") == 90).all()
    pages = [Image.fromarray(np.full((5, 5), v, np.uint8)) for v in (10, 20, 30)]
    pages[0].save(tmp_path / "pages.tif", save_all=True, append_images=pages[1:])
    with pytest.raises(ImageReadError, match="3 pages"):
        read_image(tmp_path / "pages.tif")
    pages[0].save(tmp_path / "one.tif")
    assert read_image(tmp_path / "one.tif").shape == (5, 5, 3)


def test_as_bool_mask():
    assert as_bool_mask(np.array([[0, 3]], np.uint8)).tolist() == [[False, True]]
    assert as_bool_mask(np.array([[0.0, 1.0]])).tolist() == [[False, True]]
    assert as_bool_mask(torch.ones(1, 2, 3)).shape == (2, 3)
    assert as_bool_mask(np.zeros((2, 3, 1), bool)).shape == (2, 3)
    for bad, match in [(np.array([[0.2, 1.0]]), "only 0 and 1"), (np.zeros((2, 2, 2)), "2-D"),
                       (np.zeros((0, 3)), "empty"), (np.array([[np.nan]]), "NaN"), ("mask", "numpy")]:
        with pytest.raises(InputError, match=match):
            as_bool_mask(bad)


# ---------------------------------------------------------------- write_png_atomic

def test_write_png_roundtrip(tmp_path):
    rng = np.random.default_rng(1)
    m = rng.random((9, 11)) > 0.5
    out = write_png_atomic(tmp_path / "sub" / "m.png", m)
    assert out.exists() and (read_mask(out) == m).all()
    assert set(np.unique(cv2.imread(str(out), cv2.IMREAD_UNCHANGED)).tolist()) <= {0, 255}
    rgb = rng.integers(0, 256, (9, 11, 3), dtype=np.uint8)
    assert (read_image(write_png_atomic(tmp_path / "rgb.png", rgb)) == rgb).all()
    rgba = rng.integers(0, 256, (9, 11, 4), dtype=np.uint8)
    back = np.asarray(Image.open(write_png_atomic(tmp_path / "rgba.png", rgba)))
    assert (back == rgba).all()
    g16 = rng.integers(0, 65536, (9, 11), dtype=np.uint16)
    assert (cv2.imread(str(write_png_atomic(tmp_path / "g16.png", g16)), cv2.IMREAD_UNCHANGED) == g16).all()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g16.png", "rgb.png", "rgba.png", "sub"]


def test_write_png_refuses(tmp_path):
    with pytest.raises(InputError, match=".png"):
        write_png_atomic(tmp_path / "x.jpg", np.zeros((2, 2), np.uint8))
    with pytest.raises(InputError, match="got shape"):
        write_png_atomic(tmp_path / "x.png", np.zeros((2, 2, 3), np.float32))
    with pytest.raises(InputError, match="empty"):
        write_png_atomic(tmp_path / "x.png", np.zeros((0, 2), np.uint8))
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="cannot write"):
        write_png_atomic(tmp_path / "file" / "x.png", np.zeros((2, 2), np.uint8))


def _png(w: int, h: int, raw: bytes, colour: int = 2, interlace: int = 0) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, interlace)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


@pytest.mark.parametrize("w,h,rows,colour", [(32, 64, 4, 2), (8, 12000, 10, 0)])
def test_a_png_with_fewer_rows_than_its_header_is_refused(tmp_path, w, h, rows, colour):
    # a whole zlib stream and an IEND: only the row count tells (Pillow fills the rest black)
    ch = 3 if colour == 2 else 1
    row = b"\x00" + bytes([100]) * (w * ch)
    (tmp_path / "short.png").write_bytes(_png(w, h, row * rows, colour))
    with pytest.raises(ImageReadError, match=f"truncated.*{rows} of {h} rows"):
        read_image(tmp_path / "short.png")
    with pytest.raises(ImageReadError, match="truncated"):
        read_mask(tmp_path / "short.png")
    (tmp_path / "whole.png").write_bytes(_png(w, h, row * h, colour))
    assert read_image(tmp_path / "whole.png").shape == (h, w, 3)


def test_a_whole_interlaced_png_is_read(tmp_path):
    w, h = 13, 11
    passes = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))
    size = sum(((h - y0 + dy - 1) // dy) * (1 + 3 * ((w - x0 + dx - 1) // dx)) for x0, y0, dx, dy in passes)
    (tmp_path / "i.png").write_bytes(_png(w, h, bytes(size), interlace=1))
    assert Image.open(tmp_path / "i.png").info.get("interlace") == 1
    assert read_image(tmp_path / "i.png").shape == (h, w, 3)
