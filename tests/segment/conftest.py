from __future__ import annotations

import pytest
import torch

from crackess.segment import EdgeSAM


@pytest.fixture(scope="session")
def edgesam_dir(fixtures_dir):
    return fixtures_dir / "edgesam"


@pytest.fixture(scope="session")
def edgesam_ckpt(edgesam_dir):
    return edgesam_dir / "edgesam_random_state.pt"


@pytest.fixture(scope="session")
def parity(edgesam_dir):
    return torch.load(edgesam_dir / "edgesam_parity.pt", weights_only=True)


@pytest.fixture(scope="session")
def edgesam(edgesam_ckpt) -> EdgeSAM:
    return EdgeSAM.from_checkpoint(edgesam_ckpt)


@pytest.fixture(scope="session")
def input_1024(parity):
    # The shared fixture omits this 12.6 MB tensor; it is regenerated bit-exactly from its seed.
    g = torch.Generator().manual_seed(1)
    x = torch.randn(1, 3, 1024, 1024, generator=g)
    assert torch.equal(x.flatten()[:16], parity["input_1024.first16"])
    assert abs(x.double().sum().item() - parity["input_1024.sum"].item()) < 1e-2
    return x


def max_err(a, b) -> float:
    a = torch.as_tensor(a).float()
    b = torch.as_tensor(b).float()
    assert a.shape == b.shape, f"shape {tuple(a.shape)} != {tuple(b.shape)}"
    return (a - b).abs().max().item()
