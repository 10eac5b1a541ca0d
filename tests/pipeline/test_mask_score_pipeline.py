"""The pipeline drops the detector boxes whose masks score below ``min_mask_score``, and only those."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crackess import InputError, Pipeline
from crackess.data.io import read_image
from crackess.segment.mask_score import MaskScoreHead


@pytest.fixture(scope="module")
def frame(data_dir):
    stems = (data_dir / "uav_crack_kaggle" / "splits" / "val.txt").read_text().split()
    return read_image(data_dir / "uav_crack_kaggle" / "images" / f"{stems[0]}.jpg")


def _constant_head(logit: float) -> MaskScoreHead:
    head = MaskScoreHead(width=4).eval()
    with torch.no_grad():
        head.out.weight.zero_()
        head.out.bias.fill_(logit)
    return head


@pytest.fixture(scope="module")
def plain():
    return Pipeline.from_pretrained(points=0, min_mask_score=0.0)


def test_boxes_above_the_cut_change_nothing(plain, frame, one_thread):
    ref = plain(frame)
    assert len(ref.boxes) > 0
    r = Pipeline(plain.segmenter, plain.detector, plain.kernel_head, config=plain.config, hr_head=plain.hr_head,
                 mask_score=_constant_head(8.0), min_mask_score=0.5)(frame)
    assert np.array_equal(r.mask, ref.mask) and np.array_equal(r.boxes, ref.boxes)
    assert r.mask_scores.shape == (len(ref.boxes),) and np.all(r.mask_scores > 0.99)
    assert r.dropped_boxes.shape == (0, 4)


def test_boxes_below_the_cut_are_dropped_with_their_masks(plain, frame, one_thread):
    ref = plain(frame)
    pipe = Pipeline(plain.segmenter, plain.detector, plain.kernel_head, config=plain.config, hr_head=plain.hr_head,
                    mask_score=_constant_head(-8.0), min_mask_score=0.5)
    r = pipe(frame)
    assert not r.mask.any() and not r.initial_mask.any() and r.cracks == []
    assert len(r.boxes) == 0 and np.array_equal(r.dropped_boxes, ref.boxes)
    assert "dropped_boxes" in r.to_dict()
    # the caller chose its boxes: none is dropped
    given = pipe(frame, boxes=ref.boxes)
    assert np.array_equal(given.mask, plain(frame, boxes=ref.boxes).mask) and len(given.dropped_boxes) == 0


def test_a_cut_without_a_head_is_refused(plain):
    with pytest.raises(InputError, match="mask-score head"):
        Pipeline(plain.segmenter, plain.detector, plain.kernel_head, config=plain.config, hr_head=plain.hr_head,
                 min_mask_score=0.3)


def test_the_cut_comes_from_the_head_file_unless_given(plain, tmp_path):
    head = _constant_head(0.0)
    head.min_mask_score = 0.42
    head.save(tmp_path / "mask_score.pt")
    pipe = Pipeline.from_checkpoints(*(plain_paths()), mask_score=tmp_path / "mask_score.pt", points=0)
    assert pipe.config.min_mask_score == 0.42
    assert pipe.with_config(min_mask_score=0.1).config.min_mask_score == 0.1
    assert Pipeline.from_checkpoints(*(plain_paths()), mask_score=tmp_path / "mask_score.pt", points=0,
                                     min_mask_score=0.0).config.min_mask_score == 0.0


def plain_paths():
    from crackess.pipeline.chain import WEIGHTS_DIR

    return WEIGHTS_DIR / "segmenter.pt", WEIGHTS_DIR / "detector.pt"
