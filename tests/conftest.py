"""Shared test set-up: where the parity fixtures and datasets live, and which devices to test on.

They are read from ``../shared`` next to the repository (override with
``CRACKESS_SHARED``). Without them the tests that need them are skipped,
unless ``CRACKESS_REQUIRE_SHARED=1`` (set by CI), where they fail instead.
Tests that use them carry the ``fixture`` or ``data`` marker, so
``pytest -m "not data"`` runs the rest.

The ``device`` fixture runs a test once per device: ``cpu`` always, ``cuda`` where
torch sees a GPU (the path ``cmrm_engine="auto"`` picks there).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from .threads import single_thread

# Under pytest-xdist (`make test`), each worker gets its share of the cores: two workers each using
# every core's thread would oversubscribe the CPU (the quick tests then ran 1.6x slower than in one
# process). Tests that time or compare thread counts set their own.
if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))))

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("CRACKESS_SHARED", REPO.parent / "shared"))
FIXTURES = SHARED / "fixtures"
DATA = SHARED / "data"


def _need(path: Path, what: str) -> Path:
    if not path.exists():
        msg = f"{what} not found at {path} (set CRACKESS_SHARED)"
        if os.environ.get("CRACKESS_REQUIRE_SHARED") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return _need(FIXTURES, "parity fixtures")


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return _need(DATA, "crack datasets")


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    return torch.device(request.param)


def pytest_collection_modifyitems(config, items):
    # the markers pyproject.toml declares follow from the fixtures a test asks for, directly or not
    for item in items:
        names = getattr(item, "fixturenames", ())
        if "fixtures_dir" in names:
            item.add_marker(pytest.mark.fixture)
        if "data_dir" in names:
            item.add_marker(pytest.mark.data)


@pytest.fixture
def one_thread():
    """Parity tests run single-threaded: a multi-threaded LayerNorm on 2-core
    machines was seen to be off by ~6e-4 now and then in fresh processes."""
    with single_thread():
        yield
