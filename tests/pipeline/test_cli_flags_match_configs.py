"""The command-line flags say what the config dataclasses say: the same defaults and choices for
the pipeline's settings, and a flag for every setting of a segmenter training run."""

from __future__ import annotations

import argparse
from dataclasses import MISSING, fields

import pytest

from crackess.cli import train_segmenter as cli_train_segmenter
from crackess.cli._pipe import add_pipeline_args
from crackess.pipeline.config import PipelineConfig
from crackess.train.segmenter import SegmenterTrainConfig


def _actions(add) -> dict[str, argparse.Action]:
    p = argparse.ArgumentParser()
    add(p)
    return {a.dest: a for a in p._actions}


# flags whose default differs from the config field's on purpose, and why
PIPELINE_DIFFERENCES: dict[str, str] = {}


def test_pipeline_flags_have_the_configs_defaults_and_choices():
    acts = _actions(add_pipeline_args)
    cfg = {f.name: f for f in fields(PipelineConfig)}
    shared = sorted(set(acts) & set(cfg))
    assert len(shared) >= 10, shared
    for name in shared:
        a, f = acts[name], cfg[name]
        if name in PIPELINE_DIFFERENCES:
            continue
        # a flag without a default leaves the setting to the config (or to the weight file's own)
        assert a.default is None or a.default == f.default, (name, a.default, f.default)
    # every choice a flag offers is accepted by the config, and the config accepts no other
    for name in ("points", "cmrm_engine", "precision"):
        for v in acts[name].choices:
            PipelineConfig(**{name: v})
    from crackess.errors import InputError

    for name, bad in (("points", 3), ("cmrm_engine", "cuda"), ("precision", "fp16")):
        assert bad not in acts[name].choices
        with pytest.raises(InputError):
            PipelineConfig(**{name: bad})


# the config fields a command line cannot carry, and why
TRAIN_WITHOUT_FLAG = {"data_root": "set by CRACKESS_DATA"}


def test_every_segmenter_training_setting_has_a_flag_with_its_default():
    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    cli_train_segmenter.register(sub)
    acts = {}
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for sp in a.choices.values():
                acts.update({x.dest: x for x in sp._actions})
    # the flags whose names differ from the fields
    renamed = {"augment": "no_augment", "box_jitter": "no_box_jitter", "progress": "no_progress",
               "cache_passes": "cache_embeddings"}
    missing = []
    for f in fields(SegmenterTrainConfig):
        flag = renamed.get(f.name, f.name)
        if f.name in TRAIN_WITHOUT_FLAG and flag not in acts:
            continue
        if flag not in acts:
            missing.append(f.name)
            continue
        a = acts[flag]
        if f.default is MISSING or f.name in renamed and flag.startswith("no_"):
            continue
        assert a.default == f.default or (a.default is None and f.default is None), (f.name, a.default, f.default)
    assert not missing, f"SegmenterTrainConfig fields without a flag: {missing}"
