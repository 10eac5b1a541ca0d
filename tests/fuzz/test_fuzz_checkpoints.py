"""Checkpoint loaders on truncated, bit-flipped, wrong-architecture and hostile files."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings

from crackess.errors import CheckpointError, UnsafeCheckpointError

from . import cases as C


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    paths = C.small_checkpoints(tmp_path_factory.mktemp("ckpt"))
    return paths, {k: p.read_bytes() for k, p in paths.items()}


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("cases")


def test_valid_files_load(good):
    loads = C.loaders()
    for arch, path in good[0].items():
        assert C.check_checkpoint(loads[arch], path, path.with_suffix(".marker")) == "ok"


@settings(max_examples=40, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(C.checkpoint_mutations())
def test_mutated_checkpoint_loads_or_typed_error(good, work, m):
    paths, raw = good
    src, loader, mut, seed = m
    marker = work / f"marker-{seed}"
    path = work / "case.pt"
    path.write_bytes(C.mutate_checkpoint(raw[src], mut, seed, paths[src], marker))
    C.check_checkpoint(C.loaders()[loader], path, marker)


@pytest.mark.parametrize("payload", sorted(C.hostile_payloads(C.Path("x"))))
@pytest.mark.parametrize("loader", ["edgesam", "yolov8", "kernel_head"])
def test_hostile_pickles_refused_without_running(work, payload, loader):
    marker = work / f"hostile-{payload}-{loader}"
    path = work / f"{payload}.pt"
    path.write_bytes(C.hostile_payloads(marker)[payload])
    with pytest.raises(CheckpointError) as ei:
        C.loaders()[loader](path)
    assert not marker.exists()
    if payload in ("zip_reduce", "ultralytics_like"):
        assert isinstance(ei.value, UnsafeCheckpointError)


# --------------------------------------------------------------- bugs the suite found (fixed; kept as regressions)

def _resave(src, dst, edit):
    import torch

    obj = torch.load(src, weights_only=True)
    edit(obj)
    torch.save(obj, dst)
    return dst


def test_regression_edgesam_config_not_int(good, work):
    path = _resave(good[0]["edgesam"], work / "cfg.pt", lambda o: o["config"].update(img_size="big"))
    with pytest.raises(CheckpointError):
        C.loaders()["edgesam"](path)


def test_regression_kernel_head_foreign_config(good, work):
    path = _resave(good[0]["edgesam"], work / "arch.pt", lambda o: o.update(arch="kernel-head"))
    with pytest.raises(CheckpointError):
        C.loaders()["kernel_head"](path)
