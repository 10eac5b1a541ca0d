"""Shared frames and tiny random weights for the fault-injection tests."""

from __future__ import annotations

import pytest

from ..threads import single_thread
from . import harness as H


@pytest.fixture(scope="session")
def weights(tmp_path_factory):
    with single_thread():
        return H.make_weights(tmp_path_factory.mktemp("weights"))


@pytest.fixture(scope="session")
def frames(data_dir, tmp_path_factory):
    folder = tmp_path_factory.mktemp("frames")
    return folder, H.make_frames(data_dir, folder, n_good=6, n_bad=3)


@pytest.fixture(scope="session")
def reference(frames, weights, tmp_path_factory):
    """One uninterrupted CLI run: the masks every other run must reproduce bit for bit."""
    folder, keys = frames
    out = tmp_path_factory.mktemp("reference")
    r = H.run_to_end(H.inspect_argv(folder, out, weights))
    assert r.returncode == 0, r.stderr
    v = H.verify(folder, out, keys)
    assert not v["problems"], v["problems"]
    return out, H.masks(out, keys["good"])


@pytest.fixture
def tiny_pipe(weights):
    from crackess.pipeline import Pipeline

    with single_thread():
        yield Pipeline.from_checkpoints(weights["segmenter"], weights["detector"], points=2, max_boxes=2)
