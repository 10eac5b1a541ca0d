"""crackess.data.augment: seeded, and image and mask move together."""

from __future__ import annotations

import numpy as np
import pytest

from crackess.data.augment import (
    ColorJitter,
    Compose,
    RandomFlip,
    RandomRot90,
    RandomScaleCrop,
    Resize,
    default_train_augment,
)
from crackess.data.datasets import CrackDataset
from crackess.data.sample import Sample
from crackess.errors import InputError


def _marked(h=20, w=30) -> Sample:
    """An image whose red channel equals the mask, so any misalignment shows."""
    rng = np.random.default_rng(0)
    mask = np.zeros((h, w), bool)
    mask[3 * h // 20:6 * h // 20 + 1, 2 * w // 30:25 * w // 30] = True
    mask[8 * h // 20:18 * h // 20, 2 * w // 3] = True
    img = rng.integers(0, 100, (h, w, 3), dtype=np.uint8)
    img[..., 0] = np.where(mask, 255, 0)
    return Sample(img, mask, "m", "test")


def _aligned(s: Sample) -> bool:
    return bool(((s.image[..., 0] > 127) == s.mask).all())


@pytest.mark.parametrize("t", [RandomFlip(1.0, 1.0), RandomFlip(1.0, 0.0), RandomRot90(1.0)])
def test_geometric_keep_alignment_and_pixels(t):
    s = _marked()
    rng = np.random.default_rng(5)
    out = t(s, rng)
    assert _aligned(out)
    assert out.mask.sum() == s.mask.sum()
    assert out.image.flags.c_contiguous and out.mask.flags.c_contiguous


def test_rot90_swaps_sides_and_covers_all_angles():
    s = _marked()
    shapes = {RandomRot90(1.0)(s, np.random.default_rng(i)).mask.shape for i in range(30)}
    assert shapes == {(20, 30), (30, 20)}
    assert RandomRot90(0.0)(s, np.random.default_rng(0)) is s


def test_scale_crop_size_alignment_and_crack_preference():
    s = _marked()
    t = RandomScaleCrop((16, 16), scale=(0.5, 2.0))
    for i in range(20):
        out = t(s, np.random.default_rng(i))
        assert out.mask.shape == (16, 16) and out.image.shape == (16, 16, 3)
        assert out.mask.any()  # prefer_crack finds the crack
    # Upscaling keeps mask and image edges together (red channel resized alongside).
    out = RandomScaleCrop((40, 60), scale=(2.0, 2.0))(s, np.random.default_rng(0))
    assert ((out.image[..., 0] > 127) == out.mask).mean() > 0.98


def test_scale_crop_pads_by_reflection_when_too_small():
    s = _marked(6, 8)
    out = RandomScaleCrop((32, 40), scale=(1.0, 1.0))(s, np.random.default_rng(0))
    assert out.mask.shape == (32, 40)
    assert _aligned(out)
    assert RandomScaleCrop(5, scale=(1, 1))(_marked(1, 1), np.random.default_rng(0)).mask.shape == (5, 5)


def test_color_jitter_leaves_mask_alone():
    s = _marked()
    out = ColorJitter(0.5, 0.5, 0.5, 0.1, p=1.0)(s, np.random.default_rng(1))
    assert out.mask is s.mask
    assert not np.array_equal(out.image, s.image)
    assert out.image.dtype == np.uint8


def test_same_seed_same_output_on_real_image(data_dir):
    ds = CrackDataset(data_dir / "uav75", "val")
    s = ds[0]
    t = default_train_augment(size=256)
    a = t(s, np.random.default_rng(42))
    b = t(s, np.random.default_rng(42))
    c = t(s, np.random.default_rng(43))
    assert np.array_equal(a.image, b.image) and np.array_equal(a.mask, b.mask)
    assert not np.array_equal(a.image, c.image)
    assert a.mask.shape == (256, 256)


def test_resize():
    s = _marked()
    out = Resize((10, 15))(s)
    assert out.mask.shape == (10, 15)
    assert Resize(20)(Sample(s.image[:, :20].copy(), s.mask[:, :20].copy(), "m", "t")).mask.shape == (20, 20)


def test_bad_arguments():
    s = _marked()
    with pytest.raises(InputError, match="Generator"):
        RandomFlip()(s, 0)
    with pytest.raises(InputError, match="probability"):
        RandomFlip(1.5)
    with pytest.raises(InputError, match="scale"):
        RandomScaleCrop(8, scale=(2.0, 1.0))
    with pytest.raises(InputError, match="positive"):
        Resize((0, 4))
    with pytest.raises(InputError, match="callables"):
        Compose([1])
    with pytest.raises(InputError, match="hue"):
        ColorJitter(hue=0.9)


def _pavement(h=96, w=128) -> Sample:
    rng = np.random.default_rng(1)
    img = rng.integers(70, 110, (h, w, 3), dtype=np.uint8)
    mask = np.zeros((h, w), bool)
    mask[:, 60:63] = True                          # a vertical crack across the whole image
    img[mask] = 20
    return Sample(img, mask, "p", "test")


def test_painted_markings_cover_image_and_clear_the_mask_under_the_paint():
    from crackess.data.augment import PaintedMarkings

    s = _pavement()
    t = PaintedMarkings(p=1.0, width=(0.2, 0.3), max_bands=1)
    painted = 0
    for seed in range(6):
        out = t(s, np.random.default_rng(seed))
        bright = out.image.max(axis=2) > 150            # the surface is at most 110
        painted += bright.mean() > 0.05
        assert not (bright & out.mask).any()            # no crack shows through the paint
        assert (out.mask <= s.mask).all()               # paint only removes crack, never adds
    assert painted >= 3
    out = t(s, np.random.default_rng(3))
    # seeded, and p=0 changes nothing while drawing as many numbers
    again = t(s, np.random.default_rng(3))
    assert (again.image == out.image).all()
    r1, r2 = np.random.default_rng(9), np.random.default_rng(9)
    off = PaintedMarkings(p=0.0, max_bands=1)(s, r1)
    assert off is s
    PaintedMarkings(p=1.0, max_bands=1)(s, r2)
    assert r1.random() == r2.random()


@pytest.mark.parametrize("kw", [dict(p=1.5), dict(width=(0.3, 0.1)), dict(width=(0, 0.2)), dict(max_bands=0)])
def test_painted_markings_bad_settings(kw):
    from crackess.data.augment import PaintedMarkings

    with pytest.raises(InputError):
        PaintedMarkings(**kw)


def test_default_augment_paints_markings_only_when_asked():
    assert "PaintedMarkings" not in repr(default_train_augment(64))
    assert "PaintedMarkings" in repr(default_train_augment(64, markings=0.3))


def test_ignore_moves_with_the_mask_through_every_geometric_transform():
    s = _marked(60, 80)
    # the ignore map is the mask itself, so any transform that moves them apart shows
    s = Sample(s.image, s.mask, s.stem, s.source, ignore=s.mask.copy())
    for seed in range(6):
        t = Compose([RandomFlip(), RandomRot90(), RandomScaleCrop(48, scale=(0.6, 1.6)), ColorJitter(p=1.0)])
        out = t(s, np.random.default_rng(seed))
        assert out.ignore is not None and out.ignore.shape == out.mask.shape
        assert np.array_equal(out.ignore, out.mask)
    out = Resize((31, 17))(s)
    assert out.ignore is not None and np.array_equal(out.ignore, out.mask)


def test_sample_refuses_a_bad_ignore_map():
    s = _marked()
    with pytest.raises(InputError, match="ignore"):
        Sample(s.image, s.mask, "x", "t", ignore=np.zeros((3, 3), bool))
    with pytest.raises(InputError, match="ignore"):
        Sample(s.image, s.mask, "x", "t", ignore=s.mask.astype(np.uint8))
