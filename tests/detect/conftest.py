"""Fixtures for the detector tests: the yolov8 reference files, loaded once."""

from __future__ import annotations

import pytest
import torch

from crackess.detect import YOLOv8

from ..threads import single_thread


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    """The machines these run on have two shared cores; one thread avoids oversubscription."""
    with single_thread():
        yield


@pytest.fixture(scope="session")
def yolo_dir(fixtures_dir):
    return fixtures_dir / "yolov8"


@pytest.fixture(scope="session")
def parity(yolo_dir):
    return torch.load(yolo_dir / "yolov8_parity.pt", weights_only=True)


@pytest.fixture(scope="session")
def loss_parity(yolo_dir):
    return torch.load(yolo_dir / "yolov8_loss_parity.pt", weights_only=True)


@pytest.fixture(scope="session")
def ref_state(yolo_dir):
    """The random model's state dict, fp16 in the file, cast to fp32 (lossless)."""
    sd = torch.load(yolo_dir / "yolov8n_random_state.pt", weights_only=True)
    return {k: v.float() if v.is_floating_point() else v for k, v in sd.items()}


@pytest.fixture(scope="session")
def ref_model(ref_state) -> YOLOv8:
    m = YOLOv8("n", 1)
    m.load_state_dict(ref_state)
    return m.eval()
