"""Concepts that exist once: the crack record, the box IoU, the CMRM variant check, the file checks,
CMRM's input checks and each step of its algorithm, the export switch, the image-suffix list and
the temporary-file rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from crackess import Crack, InputError
from crackess._checks import POINT_VARIANTS, check_point_variant
from crackess.detect.box_ops import box_iou as box_iou_torch
from crackess.metrics import CrackMeasurement
from crackess.metrics.detection import box_iou as box_iou_numpy
from crackess.pipeline.result import measure_mask


def test_a_crack_carries_every_measurement_field():
    meas = {f.name for f in dataclasses.fields(CrackMeasurement)}
    assert meas <= {f.name for f in dataclasses.fields(Crack)}
    m = np.zeros((40, 60), bool)
    m[10:13, 5:55] = True
    (c,) = measure_mask(m, mm_per_px=0.5)
    d = c.to_dict()
    # the measurements, and the crack's type and severity (docs/survey.md)
    assert set(d) == meas | {"distress", "severity"} and d["area_mm2"] == pytest.approx(0.25 * c.area_px)
    assert d["elongation"] > 0.9 and d["distress"] == "transverse" and d["severity"] == "low"
    assert c.mask.shape == (int(c.bbox_xyxy[3] - c.bbox_xyxy[1]), int(c.bbox_xyxy[2] - c.bbox_xyxy[0]))


def test_tensor_and_numpy_box_iou_agree():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (40, 2))
    wh = rng.uniform(0, 30, (40, 2))
    wh[:5] = 0                                             # degenerate boxes give 0, never NaN
    boxes = np.concatenate([xy, xy + wh], 1)
    a, b = boxes[:25], boxes[10:]
    ref = box_iou_numpy(a, b)
    out = box_iou_torch(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    assert np.isfinite(out).all() and np.abs(out - ref).max() < 1e-12
    batched = box_iou_torch(torch.from_numpy(np.stack([a, a])), torch.from_numpy(np.stack([a, a])))
    assert batched.shape == (2, 25, 25) and torch.allclose(batched[1], torch.from_numpy(box_iou_numpy(a, a)))


@pytest.mark.parametrize("bad", [1, 3, 8, -2, True, 4.5, "4", None])
def test_one_point_variant_check(bad):
    with pytest.raises(InputError, match="0, 2, 4 or 6"):
        check_point_variant(bad)
    assert [check_point_variant(p) for p in POINT_VARIANTS] == [0, 2, 4, 6]


def _sources():
    from pathlib import Path

    import crackess

    root = Path(crackess.__file__).parent
    return {p.relative_to(root).as_posix(): p.read_text() for p in root.rglob("*.py")}


@pytest.mark.parametrize("text", ["must both be (B, 1, H, W)", "points must be 2, 4 or 6"])
def test_cmrm_input_checks_are_written_once(text):
    holders = [name for name, src in _sources().items() if text in src]
    assert holders == ["refine/prompts.py"], holders


def test_both_engines_refuse_bad_inputs_with_the_same_words():
    from crackess.refine.engines import extract_prompts, extract_prompts_opencv

    m = torch.zeros(2, 1, 32, 32, dtype=torch.bool)
    k = torch.zeros(2, dtype=torch.long)
    for engine in (extract_prompts, extract_prompts_opencv):
        with pytest.raises(InputError, match=r"must both be \(B, 1, H, W\), got \(2, 1, 32, 32\) and \(2, 32, 32\)"):
            engine(m, m[:, 0], k, 4)
        with pytest.raises(InputError, match="points must be 2, 4 or 6, got 3"):
            engine(m, m, k, 3)


def test_each_cmrm_step_has_one_home():
    """Algorithm 2's slice rule, the contour search and the labelling round each live in one file."""
    srcs = _sources()
    for text, home in [("i * slice_step(", "refine/candidates.py"), ("cv2.findContours(", "refine/components.py"),
                       ("def one_round", "refine/rounds.py"), ("cv2.MORPH_ELLIPSE", "refine/erosion.py")]:
        holders = sorted(name for name, src in srcs.items() if text in src and name.startswith("refine/"))
        assert holders == [home], (text, holders)


def test_the_export_switch_is_asked_in_one_place():
    """Only :mod:`crackess.graph` asks torch whether a call is being recorded, and compiles
    TorchScript; everything else asks ``is_exporting()`` / ``is_dynamo_tracing()``."""
    asks = ("jit.is_tracing(", "onnx.is_in_onnx_export(", "compiler.is_compiling(", "jit.CompilationUnit(",
            "jit.is_scripting(")
    holders = sorted({name for name, src in _sources().items() for a in asks if a in src})
    assert all(name.startswith("graph/") for name in holders), holders


def test_one_image_suffix_list():
    holders = [name for name, src in _sources().items() if '".webp"' in src]
    assert holders == ["data/datasets.py"], holders
    from crackess.data.datasets import IMAGE_EXTENSIONS
    from crackess.inspect.folder import IMAGE_SUFFIXES

    assert IMAGE_SUFFIXES is IMAGE_EXTENSIONS


def test_one_temporary_file_rule(tmp_path):
    """Every temporary file crackess writes is named by ``_files`` and recognised by it: a crashed
    export's file and a crashed result's file are both found by the same rule."""
    import re

    from crackess._files import atomic_write_bytes, remove_stale_temps, temp_path, temp_target

    code = {name: "\n".join(line for line in src.splitlines() if not line.lstrip().startswith("#"))
            for name, src in _sources().items()}
    holders = sorted(name for name, src in code.items() if re.search(r"""\.tmp["']""", src) or "mkstemp(" in src)
    assert holders == ["_files.py", "inspect/folder.py"], holders      # folder.py: its write probe
    t = temp_path(tmp_path / "graph.onnx")
    assert t.exists() and temp_target(t.name) == "graph.onnx" and temp_target("graph.onnx") is None
    atomic_write_bytes(tmp_path / "a.json", b"{}")
    assert remove_stale_temps(tmp_path) == [t] and (tmp_path / "a.json").exists()
