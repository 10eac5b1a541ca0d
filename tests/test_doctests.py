"""The ``Example:`` blocks of the public entry points run as written."""

from __future__ import annotations

import doctest
import importlib
from pathlib import Path

import pytest

MODULES = ["crackess.pipeline.config", "crackess.pipeline.chain", "crackess.segment.edge_sam", "crackess.detect.model"]


@pytest.mark.parametrize("name", MODULES)
def test_examples_run(name, monkeypatch):
    monkeypatch.chdir(Path(__file__).resolve().parents[1])      # examples name paths from the checkout root
    mod = importlib.import_module(name)
    res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert res.attempted > 0, f"{name} has no Example: block"
    assert res.failed == 0
