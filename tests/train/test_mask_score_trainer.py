"""The mask-score trainer: its cache judges kept boxes exactly, it trains and resumes, and it
refuses a resume with other settings."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crackess import InputError, Pipeline
from crackess.data.datasets import open_dataset
from crackess.metrics.segmentation import SegMetrics
from crackess.train.mask_score import (
    MaskScoreConfig,
    ScoreCache,
    auc,
    box_report,
    box_scores,
    choose_cut,
    collect_tiles,
    fit_head,
)


@pytest.fixture(scope="module")
def frames(data_dir):
    ds = open_dataset("uav_crack_kaggle:val", data_root=data_dir)
    return torch.utils.data.Subset(ds, [0, 1, 2])


@pytest.fixture(scope="module")
def pipe():
    return Pipeline.from_pretrained(points=0, conf=0.05, min_mask_score=0.0)


@pytest.fixture(scope="module")
def cache(pipe, frames):
    return collect_tiles(pipe, frames, markings=True, progress=False)


def test_the_cache_gives_the_pipelines_frame_dice(pipe, frames, cache):
    assert cache.frames == 6 and len(cache.box) > 0 and len(cache.grey) == len(cache.tile_frame)
    want = []
    for i in range(len(frames)):
        s = frames[i]
        m = SegMetrics()
        m.update(pipe(s.image).mask, s.mask)
        want.append(float(m.per_image()[0, 3]))
    got = cache.frame_dice(np.ones(len(cache.box), bool))[0::2]          # the unpainted copies
    assert np.allclose(got, want, atol=1e-9)
    none = cache.frame_dice(np.zeros(len(cache.box), bool))
    assert np.all(none[cache.frame_gt > 0] == 0)


def test_a_cache_survives_a_round_trip_and_subsets_keep_their_frames(cache, tmp_path):
    cache.save(tmp_path / "c.npz")
    back = ScoreCache.load(tmp_path / "c.npz")
    assert np.array_equal(back.grey, cache.grey) and np.array_equal(back.group_sig, cache.group_sig)
    keep = np.arange(cache.frames) % 2 == 0
    sub = cache.subset_frames(keep)
    assert sub.frames == keep.sum()
    assert np.allclose(sub.frame_dice(np.ones(len(sub.box), bool)),
                       cache.frame_dice(np.ones(len(cache.box), bool))[keep])


def test_choose_cut_prefers_the_boxes_on_cracks(cache):
    perfect = cache.has_crack.astype(float)
    cut, (dice, _) = choose_cut(cache, perfect)
    every = box_report(cache, np.ones(len(cache.box), bool))["dice_crack_frames"]
    assert dice >= every - 1e-9
    assert auc(np.array([0.1, 0.1, 0.9]), np.array([False, True, True])) == pytest.approx(0.75)


def test_the_head_trains_resumes_and_refuses_other_settings(cache, tmp_path):
    cfg = MaskScoreConfig(data=["x"], out=str(tmp_path), width=4, epochs=1, batch=8, progress=False)
    logs: list[str] = []
    head = fit_head(cache, cfg, tmp_path, log=logs.append)
    scores = box_scores(head, cache)
    assert scores.shape == (len(cache.box),) and np.all((scores >= 0) & (scores <= 1))
    assert (tmp_path / "last.pt").exists() and "epoch 1/1" in logs[-1]
    more = MaskScoreConfig(data=["x"], out=str(tmp_path), width=4, epochs=2, batch=8, progress=False, resume=True)
    with pytest.raises(InputError, match="epochs"):
        fit_head(cache, more, tmp_path, log=logs.append)
    other = MaskScoreConfig(data=["x"], out=str(tmp_path), width=4, epochs=1, batch=8, progress=False, resume=True,
                            lr=1e-4)
    with pytest.raises(InputError, match="lr"):
        fit_head(cache, other, tmp_path, log=logs.append)
    same = MaskScoreConfig(data=["x"], out=str(tmp_path), width=4, epochs=1, batch=8, progress=False, resume=True)
    again = fit_head(cache, same, tmp_path, log=logs.append)
    assert any("resumed" in line for line in logs)
    assert all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), head.state_dict().values()))


@pytest.mark.parametrize("bad", [{"conf": 0.0}, {"holdout": 1.0}, {"epochs": 0}, {"lr": float("nan")}, {"data": []}])
def test_bad_settings_are_refused_by_name(bad):
    kw = {"data": ["x"], "out": "o", **bad}
    with pytest.raises(InputError, match=next(iter(bad)) if "data" not in bad else "training set"):
        MaskScoreConfig(**kw)
