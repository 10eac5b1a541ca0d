"""One frozen PipelineConfig: built once, checked field by field, varied with dataclasses.replace."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from crackess import ImageError, InputError, Pipeline, PipelineConfig
from crackess.detect import YOLOv8
from crackess.segment import EdgeSAM
from crackess.segment.mask_score import MaskScoreHead


@pytest.fixture(scope="module")
def seg():
    torch.manual_seed(0)
    return EdgeSAM(img_size=64, upsample_mode="bilinear").eval()


@pytest.mark.parametrize("field,value", [
    ("points", 3), ("max_boxes", 0), ("conf", 1.5), ("conf", float("nan")), ("iou", -0.1), ("det_imgsz", 8),
    ("paste_chunk", 0), ("min_crack_area", -1), ("merge_gap", 2.5), ("fallback", "nearest"),
    ("max_downscale", 0.1), ("det_tile", -4), ("det_overlap", 0.9), ("det_overlap", True),
    ("mask_threshold", 50.0), ("cmrm_engine", "cuda"),
    ("initial_mask", "yes"), ("max_boxes", True), ("min_mask_score", 1.5), ("min_mask_score", True),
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
    with pytest.raises(AttributeError, match="with_config"):
        pipe.points = 4                                                  # type: ignore[misc]
    with pytest.raises(AttributeError, match="read-only"):
        pipe.config = dataclasses.replace(pipe.config, conf=0.9)         # type: ignore[misc]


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


@pytest.fixture(scope="module")
def det_pipe(seg):
    torch.manual_seed(0)
    det = YOLOv8("n", nc=1, names={0: "crack"}).eval()
    return Pipeline(seg, det, None, 4, det_imgsz=64, max_downscale=None, mask_score=MaskScoreHead())


def _run(pipe, size=64, boxes=None):
    img = (np.random.default_rng(0).random((size, size, 3)) * 255).astype(np.uint8)
    return pipe(img, boxes=boxes)


def _detector_batch(pipe, size):
    """How many tiles the sliced detector runs on a ``size x size`` frame."""
    seen = []
    hook = pipe.core.detector.register_forward_pre_hook(lambda _m, args: seen.append(args[0].shape[0]))
    try:
        with torch.no_grad():
            pipe.core.detect(torch.zeros(1, 3, size, size))
    finally:
        hook.remove()
    return seen


# field -> (another valid value, what shows that a pipeline runs with it)
EFFECTS = {
    "points": (2, lambda p: p.refiner.points),
    "max_boxes": (1, lambda p: (p.core.postprocess.max_det, _refused(p, lambda: _run(p, boxes=[[0, 0, 9, 9]] * 2)))),
    "conf": (0.6, lambda p: p.core.postprocess.conf),
    "iou": (0.4, lambda p: p.core.postprocess.iou),
    "det_imgsz": (96, lambda p: p.core.det_imgsz),
    "fixed_kernel": (9, lambda p: p.refiner.fixed_index),
    "device": ("cuda", lambda p: next(p.core.segmenter.parameters()).device.type),
    "paste_chunk": (2, lambda p: p.config.paste_chunk),
    "min_crack_area": (10 ** 9, lambda p: len(_run(p, boxes=[[0, 0, 63, 63]]).cracks)),
    "merge_gap": (3, lambda p: p.config.merge_gap),
    "fallback": ("recrop", lambda p: p.refiner.fallback),
    "max_downscale": (1.0, lambda p: p.core.seg_tile),
    "det_tile": (32, lambda p: p.core.det_tile),
    "det_overlap": (0.5, lambda p: _detector_batch(p, 160)),
    "mask_threshold": (-19.0, lambda p: int(_run(p, boxes=[[0, 0, 63, 63]]).mask.sum())),
    "cmrm_engine": ("tensor", lambda p: p.active_cmrm_engine),
    "precision": ("bf16", lambda p: p.core.precision),
    "initial_mask": (False, lambda p: p.core.keep_initial),
    "max_pixels": (100, lambda p: _refused(p, lambda: _run(p))),
    "fuse_boxes": (0.0, lambda p: p.core.fuse_boxes),
    "neg_clearance": (0, lambda p: p.refiner.neg_clearance),
    "min_mask_score": (0.4, lambda p: p.core.min_mask_score),
}


def _refused(pipe, call) -> str:
    try:
        call()
    except (InputError, ImageError) as e:
        return type(e).__name__
    return "ran"


def test_every_setting_has_an_effect_probe():
    assert set(EFFECTS) == set(PipelineConfig.field_names())


@pytest.mark.parametrize("field", sorted(EFFECTS))
def test_with_config_makes_every_change_take_effect(det_pipe, field):
    from crackess.pipeline.precision import check_precision

    value, effect = EFFECTS[field]
    if field == "precision":
        try:
            check_precision("bf16", torch.device("cpu"))
        except InputError:
            pytest.skip("this CPU has no native bf16: the pipeline refuses precision='bf16' here (tested elsewhere)")
    if field == "device" and not torch.cuda.is_available():
        pytest.skip("one device only: a pipeline moved to CUDA needs a GPU")
    new = det_pipe.with_config(**{field: value})
    assert new is not det_pipe and getattr(new.config, field) == value
    if field != "device":
        assert getattr(new, field) == value                      # the generated read-only view
    assert effect(new) != effect(det_pipe), field                # the change reached the part that uses it
    assert getattr(det_pipe.config, field) != value              # the original is untouched


def test_with_config_makes_the_open_choices_again_and_refuses_unknown_fields(det_pipe):
    assert det_pipe.fallback == "initial"                        # the paper layout's choice
    tiled = det_pipe.with_config(max_downscale=1.0)
    assert tiled.fallback == "recrop" and tiled.with_config(max_downscale=None).fallback == "initial"
    assert det_pipe.with_config(max_downscale=1.0, fallback="initial").fallback == "initial"
    with pytest.raises(InputError, match="unknown Pipeline setting"):
        det_pipe.with_config(confidence=0.3)
    with pytest.raises(InputError, match="points"):
        det_pipe.with_config(points=3)


def test_every_setting_is_documented_on_the_config():
    doc = PipelineConfig.__doc__ or ""
    missing = [f for f in PipelineConfig.field_names() if f"        {f}:" not in doc]
    assert not missing, f"PipelineConfig fields without an entry in its docstring: {missing}"


def test_the_type_checker_sees_every_read_only_view():
    import ast
    import inspect

    from crackess.pipeline import chain

    tree = ast.parse(inspect.getsource(chain))
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Pipeline")
    block = next(n for n in cls.body if isinstance(n, ast.If) and "TYPE_CHECKING" in ast.unparse(n.test))
    declared = {n.target.id for n in block.body if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)}
    assert declared == set(PipelineConfig.field_names()) - {"device"}
