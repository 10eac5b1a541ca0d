"""A short detector training run on real crack images, checkpoints, resume and the CLI."""

from __future__ import annotations

import dataclasses
import math
import shutil

import numpy as np
import pytest

import crackess.train.detector as td
from crackess.cli.main import main
from crackess.detect import YOLOv8
from crackess.train.detector import DetectionSet, DetectorTrainConfig, train_detector
from crackess.checkpoints import read_checkpoint
from crackess.errors import InputError


@pytest.fixture
def threads1(one_thread):
    yield


def test_short_run_loss_falls_and_checkpoints_load(data_dir, tmp_path, threads1):
    cfg = DetectorTrainConfig(data=["uav_crack_kaggle"], out=str(tmp_path / "run"), imgsz=128, epochs=4, batch=4,
                              limit=4, val_limit=2, lr=4e-3, warmup_steps=0, augment=False, progress=False)
    res = train_detector(cfg, data_root=data_dir)
    losses = [h.loss for h in res.history]
    print("epoch losses", [round(x, 3) for x in losses])
    assert len(res.history) == 4 and res.steps == 4
    assert losses[-1] < 0.85 * losses[0]
    assert all(h.ap50 is not None and 0 <= h.ap50 <= 1 and 0 <= h.recall <= 1 for h in res.history)
    ck = read_checkpoint(res.last)
    assert ck["arch"] == "yolov8" and ck["train_state"]["epoch"] == 3 and ck["meta"]["step"] == 4
    m = YOLOv8.from_checkpoint(res.last)
    assert (m.imgsz, m.names, m.training) == (128, {0: "crack"}, False)
    assert YOLOv8.from_checkpoint(res.best).nc == 1
    assert not list((tmp_path / "run").glob(".*.tmp"))  # atomic writes leave no temporaries


def test_crash_then_resume_gives_the_same_weights(data_dir, tmp_path, monkeypatch, threads1):
    cfg = DetectorTrainConfig(data=["uav_crack_kaggle"], out=str(tmp_path / "a"), imgsz=64, epochs=2, batch=2,
                              limit=4, augment=True, progress=False, val=[])
    straight = train_detector(cfg, data_root=data_dir)

    real_save = td.atomic_save

    def crash_after_first_epoch(obj, path):
        real_save(obj, path)
        if str(path).endswith("last.pt") and obj["train_state"]["epoch"] == 0:
            raise KeyboardInterrupt

    monkeypatch.setattr(td, "atomic_save", crash_after_first_epoch)
    cfg_b = dataclasses.replace(cfg, out=str(tmp_path / "b"))
    with pytest.raises(KeyboardInterrupt):
        train_detector(cfg_b, data_root=data_dir)
    monkeypatch.setattr(td, "atomic_save", real_save)
    resumed = train_detector(cfg_b, resume=tmp_path / "b" / "last.pt", data_root=data_dir)
    assert resumed.steps == straight.steps and len(resumed.history) == 2
    a = read_checkpoint(straight.last)["train_state"]["model"]
    b = read_checkpoint(resumed.last)["train_state"]["model"]
    worst = max((a[k].float() - b[k].float()).abs().max().item() for k in a)
    print(f"straight vs crash+resume: max |Δweight| {worst:.3e}")
    assert worst == 0.0


def _set_with_empty_masks(data_dir, root):
    src = data_dir / "uav_crack_kaggle"
    stems = (src / "splits" / "train.txt").read_text().split()[:2]
    for d in ("images", "masks", "splits"):
        (root / d).mkdir(parents=True)
    for s in stems:
        shutil.copy(src / "images" / f"{s}.jpg", root / "images" / f"{s}.jpg")
    shutil.copy(src / "masks" / f"{stems[0]}.png", root / "masks" / f"{stems[0]}.png")
    import cv2

    h, w = cv2.imread(str(src / "masks" / f"{stems[1]}.png"), cv2.IMREAD_GRAYSCALE).shape
    cv2.imwrite(str(root / "masks" / f"{stems[1]}.png"), np.zeros((h, w), np.uint8))  # no crack at all
    (root / "splits" / "train.txt").write_text("\n".join(stems) + "\n")
    (root / "splits" / "val.txt").write_text("\n".join(stems) + "\n")
    return stems


def test_images_without_boxes_and_the_cli(data_dir, tmp_path, capsys, threads1):
    root = tmp_path / "mixed"
    _set_with_empty_masks(data_dir, root)
    ds = DetectionSet([f"{root}:train"], 64, augment=False)
    assert {len(ds[i][1]) == 0 for i in range(2)} == {True, False}
    rc = main(["train", "detector", "--data", str(root), "--imgsz", "64", "--epochs", "1", "--batch", "2",
               "--out", str(tmp_path / "cli"), "--no-progress", "--warmup-steps", "0"])
    out = capsys.readouterr().out
    assert rc == 0 and "val AP50" in out and (tmp_path / "cli" / "last.pt").exists()
    ck = read_checkpoint(tmp_path / "cli" / "last.pt")
    assert math.isfinite(ck["meta"]["loss"])


def test_bad_training_settings(data_dir, tmp_path, capsys):
    assert main(["train", "detector", "--data", "no_such_set", "--out", str(tmp_path)]) == 1
    assert "unknown dataset" in capsys.readouterr().err
    with pytest.raises(Exception, match="multiple of 32"):
        train_detector(DetectorTrainConfig(data=["uav_crack_kaggle"], imgsz=100), data_root=data_dir)
    (tmp_path / "x.pt").write_bytes(b"")
    assert main(["train", "detector", "--data", "uav_crack_kaggle", "--resume", str(tmp_path / "x.pt"),
                 "--data-root", str(data_dir), "--out", str(tmp_path / "o")]) == 1
    assert "empty" in capsys.readouterr().err


def test_crack_free_windows_and_markings_as_negatives(data_dir):
    from crackess.data.datasets import open_dataset
    from crackess.train.detector import crack_free_sample

    ds = open_dataset(["crackforest_cfd"], data_root=data_dir)
    s = ds[0]
    made = 0
    for seed in range(8):
        n = crack_free_sample(s, np.random.default_rng(seed))
        assert n.image.shape == s.image.shape and n.mask.shape == s.mask.shape
        if n is not s:
            made += 1
            assert not n.mask.any()
    assert made > 0
    # with every image a negative, no item has a box
    neg = DetectionSet(["crackforest_cfd"], 64, augment=True, limit=6, data_root=data_dir, negatives=1.0)
    counts = [len(neg[i][1]) for i in range(6)]
    plain = DetectionSet(["crackforest_cfd"], 64, augment=True, limit=6, data_root=data_dir)
    assert sum(counts) < sum(len(plain[i][1]) for i in range(6))
    # validation items (augment off) are never altered
    val = DetectionSet(["crackforest_cfd"], 64, augment=False, limit=2, data_root=data_dir, negatives=1.0)
    assert all(len(val[i][1]) > 0 for i in range(2))


@pytest.mark.parametrize("flag", ["--negatives", "--markings"])
def test_negative_and_marking_probabilities_are_checked(data_dir, tmp_path, capsys, flag):
    rc = main(["train", "detector", "--data", "crackforest_cfd", "--data-root", str(data_dir), flag, "1.5",
               "--out", str(tmp_path / "o")])
    assert rc == 1 and "probability" in capsys.readouterr().err


def test_native_windows_keep_the_frame_scale_and_avoid_ignored_areas():
    from crackess.data.sample import Sample

    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (700, 900, 3), dtype=np.uint8)
    mask = np.zeros((700, 900), bool)
    mask[100:103, 50:850] = True
    ignore = np.zeros_like(mask)
    ignore[400:, :] = True                      # the lower part is an area label
    s = Sample(img, mask, "f", "t", ignore=ignore)
    for seed in range(10):
        w = td.native_window(s, 256, np.random.default_rng(seed))
        side = w.mask.shape[0]
        assert w.mask.shape == (side, side) and 0.8 * 256 - 1 <= side <= 1.25 * 256 + 1
        assert w.ignore is None and w.image.shape[:2] == w.mask.shape
        # a window at the frame's own pixels: find it in the frame
        ys, xs = np.nonzero((img[:, :, 0] == w.image[0, 0, 0]) & (img[:, :, 1] == w.image[0, 0, 1]))
        assert any(np.array_equal(img[y:y + 4, x:x + 4], w.image[:4, :4]) for y, x in zip(ys, xs))
    small = Sample(img[:300, :300].copy(), mask[:300, :300].copy(), "s", "t")
    assert td.native_window(small, 256, np.random.default_rng(0)) is small   # under 1.25 x the window: whole


def test_crop_option_builds_windows_of_large_frames(data_dir):
    ds = DetectionSet(["paveseg_preview:train"], 160, True, crop=448, limit=4, data_root=data_dir)
    for i in range(4):
        im, boxes, _ = ds[i]
        assert im.shape == (3, 160, 160)
    with pytest.raises(Exception, match="crop"):
        DetectionSet(["paveseg_preview:train"], 160, True, crop=-1, limit=1, data_root=data_dir)


def test_a_resume_with_other_training_settings_is_refused_by_name(data_dir, tmp_path, threads1):
    cfg = DetectorTrainConfig(data=["uav_crack_kaggle"], out=str(tmp_path / "run"), imgsz=64, epochs=1, batch=2,
                              limit=2, val_limit=1, warmup_steps=0, augment=False, progress=False)
    res = train_detector(cfg, data_root=data_dir)
    with pytest.raises(InputError, match=r"lr 0.002 -> 0.01"):
        train_detector(dataclasses.replace(cfg, epochs=2, lr=0.01), resume=res.last, data_root=data_dir)
    # more epochs is what a resume is for
    assert len(train_detector(dataclasses.replace(cfg, epochs=2), resume=res.last, data_root=data_dir).history) >= 1
