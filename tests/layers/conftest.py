import pytest


@pytest.fixture(scope="session")
def edgesam_ckpt_path(fixtures_dir):
    return fixtures_dir / "edgesam" / "edgesam_random_state.pt"
