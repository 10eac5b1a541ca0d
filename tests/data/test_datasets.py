"""crackess.data.datasets on the shared sets and on small hand-made layouts."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from crackess.data.augment import RandomFlip
from crackess.data.datasets import (
    CombinedDataset,
    CrackDataset,
    FolderPairDataset,
    KhanhhaDataset,
    open_dataset,
)
from crackess.data.sample import Sample
from crackess.errors import DataError, ImageReadError, InputError


def _write_pair(images: Path, masks: Path, stem: str, size=(12, 10), mask_size=None, mask_ext=".png",
                image_ext=".jpg", suffix=""):
    images.mkdir(parents=True, exist_ok=True)
    masks.mkdir(parents=True, exist_ok=True)
    w, h = size
    rng = np.random.default_rng(zlib.crc32(stem.encode()))
    Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(images / f"{stem}{image_ext}")
    mw, mh = mask_size or size
    m = np.zeros((mh, mw), np.uint8)
    m[2:4, 1:6] = 255
    Image.fromarray(m).save(masks / f"{stem}{suffix}{mask_ext}")


# ---------------------------------------------------------------- shared data

def test_crack_dataset_splits(data_dir):
    root = data_dir / "crack500_448"
    assert CrackDataset.available_splits(root) == ["train", "val"]
    val = CrackDataset(root, "val")
    assert len(val) == 100 and val.name == "crack500_448:val"
    assert len(CrackDataset(root)) == 600
    s = val[0]
    assert isinstance(s, Sample)
    assert s.image.shape == (448, 448, 3) and s.image.dtype == np.uint8
    assert s.mask.shape == (448, 448) and s.mask.dtype == bool and s.mask.any()
    assert s.stem == (root / "splits" / "val.txt").read_text().split()[0]
    assert s.source == "crack500_448:val"
    assert val[-1].stem == val.stems[-1]


def test_open_dataset_specs(data_dir):
    ds = open_dataset("uav75:test", data_root=data_dir)
    assert isinstance(ds, CrackDataset) and len(ds) == 15
    assert len(open_dataset("crackforest_cfd", data_root=data_dir)) == 118
    by_path = open_dataset(str(data_dir / "uav75") + ":val")
    assert len(by_path) == 10 and by_path.name == "uav75:val"
    both = open_dataset("uav75:val,uav75:test", data_root=data_dir)
    assert isinstance(both, CombinedDataset) and len(both) == 25
    assert both[10].source == "uav75:test" and both[9].source == "uav75:val"
    with pytest.raises(IndexError):
        both[25]


def test_dataset_errors_on_shared_data(data_dir):
    with pytest.raises(DataError, match="unknown split 'test'.*available: train, val"):
        CrackDataset(data_dir / "crack500_448", "test")
    with pytest.raises(DataError, match="no splits"):
        CrackDataset(data_dir / "crackforest_cfd", "train")
    with pytest.raises(DataError, match="unknown dataset 'crack5000'.*crack500_448"):
        open_dataset("crack5000", data_root=data_dir)


@pytest.mark.parametrize("name, n", [("crack500_448", 600), ("uav_crack_kaggle", 315), ("uav75", 75),
                                     ("crackforest_cfd", 118)])
def test_every_shared_set_opens_and_verifies(data_dir, name, n):
    ds = open_dataset(name, data_root=data_dir)
    assert len(ds) == n
    ds.verify()  # every image/mask pair has equal sizes, from the headers


def test_augmentation_is_seeded_per_item_and_epoch(data_dir):
    ds = CrackDataset(data_dir / "uav75", "val", transform=RandomFlip(0.5, 0.5), seed=3)
    a = [ds[i].mask for i in range(4)]
    b = [ds[i].mask for i in range(4)]
    assert all((x == y).all() for x, y in zip(a, b))
    ds.set_epoch(1)
    c = [ds[i].mask for i in range(10)]
    ds.set_epoch(0)
    d = [ds[i].mask for i in range(10)]
    assert any(not (x == y).all() for x, y in zip(c, d))
    # A DataLoader with workers sees the same items as the plain index.
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=0)
    assert all((s.mask == m).all() for s, m in zip(loader, d))


# ---------------------------------------------------------------- hand-made layouts

def test_khanhha_layout(tmp_path):
    for split, stems in (("train", ["a", "b"]), ("test", ["c"])):
        for s in stems:
            _write_pair(tmp_path / split / "images", tmp_path / split / "masks", s, mask_ext=".jpg")
    assert KhanhhaDataset.available_splits(tmp_path) == ["test", "train"]
    tr = KhanhhaDataset(tmp_path, "train")
    assert len(tr) == 2 and tr[0].source == f"{tmp_path.name}:train"
    assert tr[0].mask.sum() == 10  # JPEG mask thresholded at 127
    assert len(KhanhhaDataset(tmp_path)) == 3
    assert isinstance(open_dataset(str(tmp_path) + ":test"), KhanhhaDataset)
    with pytest.raises(DataError, match="unknown split 'val'"):
        KhanhhaDataset(tmp_path, "val")


def test_folder_pairs_with_suffix(tmp_path):
    for s in ("x1", "x2"):
        _write_pair(tmp_path / "img", tmp_path / "lab", s, suffix="_mask", image_ext=".png")
    ds = FolderPairDataset(tmp_path / "img", tmp_path / "lab", mask_suffix="_mask", name="mine")
    assert ds.stems == ["x1", "x2"] and ds[1].source == "mine"
    with pytest.raises(DataError, match="2 image\\(s\\).*no mask.*'x1', 'x2'"):
        FolderPairDataset(tmp_path / "img", tmp_path / "lab")


def test_missing_mask_error_and_skip(tmp_path):
    _write_pair(tmp_path / "images", tmp_path / "masks", "ok")
    _write_pair(tmp_path / "images", tmp_path / "other", "lonely")
    with pytest.raises(DataError, match="no mask.*'lonely'"):
        CrackDataset(tmp_path)
    ds = CrackDataset(tmp_path, on_missing_mask="skip")
    assert ds.stems == ["ok"] and ds.skipped == ["lonely"]
    with pytest.raises(DataError, match="on_missing_mask"):
        CrackDataset(tmp_path, on_missing_mask="ignore")


def test_size_mismatch(tmp_path):
    _write_pair(tmp_path / "images", tmp_path / "masks", "bad", size=(12, 10), mask_size=(10, 12))
    ds = CrackDataset(tmp_path)
    with pytest.raises(DataError, match="12x10 but mask bad.png is 10x12"):
        ds[0]
    with pytest.raises(DataError, match="1 bad pair"):
        ds.verify()


def test_empty_and_missing_folders(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    (tmp_path / "images" / ".DS_Store").write_text("x")
    with pytest.raises(DataError, match="no images"):
        CrackDataset(tmp_path)
    with pytest.raises(DataError, match="not found"):
        CrackDataset(tmp_path / "absent")
    with pytest.raises(DataError, match="masks folder not found"):
        FolderPairDataset(tmp_path / "images", tmp_path / "nomasks")
    with pytest.raises(DataError, match="no known layout"):
        open_dataset(str(tmp_path / "images"))
    with pytest.raises(DataError, match="not found"):
        open_dataset("./does/not/exist")
    with pytest.raises(DataError, match="empty dataset spec"):
        open_dataset(" , ")


def test_split_lists_unknown_stem_and_empty_split(tmp_path):
    _write_pair(tmp_path / "images", tmp_path / "masks", "a")
    (tmp_path / "splits").mkdir()
    (tmp_path / "splits" / "train.txt").write_text("a\nghost\n")
    (tmp_path / "splits" / "val.txt").write_text("# nothing yet\n\n")
    with pytest.raises(DataError, match="no image.*'ghost'"):
        CrackDataset(tmp_path, "train")
    with pytest.raises(DataError, match="'val'.*is empty"):
        CrackDataset(tmp_path, "val")


def test_duplicate_stems_and_corrupt_image(tmp_path):
    _write_pair(tmp_path / "images", tmp_path / "masks", "a")
    _write_pair(tmp_path / "images", tmp_path / "masks", "a", image_ext=".png")
    with pytest.raises(DataError, match="several files for stem 'a'"):
        CrackDataset(tmp_path)
    (tmp_path / "images" / "a.png").unlink()
    (tmp_path / "images" / "a.jpg").write_text("not a jpeg")
    with pytest.raises(ImageReadError, match="text file"):
        CrackDataset(tmp_path)[0]


def test_transform_contract(tmp_path):
    _write_pair(tmp_path / "images", tmp_path / "masks", "a")
    with pytest.raises(DataError, match="callable"):
        CrackDataset(tmp_path, transform="flip")
    ds = CrackDataset(tmp_path, transform=lambda s, rng: {"image": s.image})
    with pytest.raises(DataError, match="expected Sample"):
        ds[0]
    with pytest.raises(TypeError):
        ds["a"]


def test_sample_checks():
    img = np.zeros((4, 5, 3), np.uint8)
    with pytest.raises(InputError, match="differ in size"):
        Sample(img, np.zeros((5, 4), bool), "s", "x")
    with pytest.raises(InputError, match="bool"):
        Sample(img, np.zeros((4, 5), np.uint8), "s", "x")
    with pytest.raises(InputError, match="uint8"):
        Sample(img.astype(np.float32), np.zeros((4, 5), bool), "s", "x")


def test_class_maps_mark_area_labels_as_ignored(tmp_path):
    root = tmp_path / "pave"
    _write_pair(root / "images", root / "masks", "a", size=(12, 10))
    _write_pair(root / "images", root / "masks", "b", size=(12, 10))
    (root / "classes").mkdir()
    codes = np.zeros((10, 12), np.uint8)
    codes[2:4, 1:6] = 30        # the crack itself: never ignored
    codes[6:9, 0:4] = 150       # an area label (alligator cracking): ignored
    codes[6:9, 8:12] = 90       # a sealed crack: a hard negative, background
    Image.fromarray(codes).save(root / "classes" / "a.png")
    ds = CrackDataset(root)
    a, b = ds[0], ds[1]
    assert a.ignore is not None and a.ignore.sum() == 12 and a.ignore[6:9, 0:4].all()
    assert not (a.ignore & a.mask).any()
    assert b.ignore is None                    # no class map: nothing ignored
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(root / "classes" / "b.png")
    with pytest.raises(DataError, match="class map"):
        CrackDataset(root)[1]


def test_the_shared_survey_frames_carry_their_alligator_areas(data_dir):
    ds = CrackDataset(data_dir / "paveseg_preview", "train")
    with_ignore = [s for s in (ds.load(i) for i in range(len(ds))) if s.ignore is not None]
    assert with_ignore and all(not (s.ignore & s.mask).any() for s in with_ignore)
