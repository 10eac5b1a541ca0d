"""One frozen PipelineConfig: built once, checked field by field, varied with dataclasses.replace."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from crackess import InputError, Pipeline, PipelineConfig
from crackess.segment import EdgeSAM


@pytest.fixture(scope="module")
def seg():
    torch.manual_seed(0)
    return EdgeSAM(img_size=64, upsample_mode="bilinear").eval()


@pytest.mark.parametrize("field,value", [
    ("points", 3), ("max_boxes", 0), ("conf", 1.5), ("conf", float("nan")), ("iou", -0.1), ("det_imgsz", 8),
    ("paste_chunk", 0), ("min_crack_area", -1), ("merge_gap", 2.5), ("fallback", "nearest"),
    ("max_downscale", 0.1), ("det_tile", -4), ("mask_threshold", 50.0), ("cmrm_engine", "cuda"),
    ("initial_mask", "yes"), ("max_boxes", True),
])
def test_every_field_is_checked_with_its_name(field, value):
    with pytest.raises(InputError, match=field.split("_")[0]):
        PipelineConfig(**{field: value})
    with pytest.raises(InputError, match=field.split("_")[0]):
        dataclasses.replace(PipelineConfig(), **{field: value})


def test_the_pipeline_keeps_one_frozen_config(seg):
    pipe = Pipeline(seg, None, None, 2, conf=0.3, max_downscale=None)
    assert pipe.config.points == pipe.points == pipe.refiner.points == 2
    assert pipe.config.conf == pipe.conf == 0.3
    assert pipe.config.fallback == pipe.fallback == "initial"            # chosen once, for the paper layout
    with pytest.raises(dataclasses.FrozenInstanceError):
        pipe.config.points = 4                                           # type: ignore[misc]
    with pytest.raises(AttributeError):
        pipe.points = 4                                                  # type: ignore[misc]


def test_a_variant_is_a_replaced_config(seg):
    pipe = Pipeline(seg, None, None, 4, conf=0.3, merge_gap=2)
    other = Pipeline(seg, config=dataclasses.replace(pipe.config, points=0))
    assert other.points == 0 and other.conf == 0.3 and other.merge_gap == 2 and other.fallback == pipe.fallback
    assert Pipeline(seg, config=pipe.config, points=6).points == 6       # explicit settings win over config


def test_unknown_settings_and_wrong_config_types_are_refused(seg):
    with pytest.raises(InputError, match="unknown Pipeline setting"):
        Pipeline(seg, None, None, 4, confidence=0.3)
    with pytest.raises(InputError, match="PipelineConfig"):
        Pipeline(seg, config={"points": 4})                              # type: ignore[arg-type]
