"""Shared by the benchmark tests."""

from __future__ import annotations

import cv2
import pytest
import torch


@pytest.fixture
def restore_threads():
    """The benchmarks set torch and OpenCV threads; give the rest of the session its settings back."""
    n, m = torch.get_num_threads(), cv2.getNumThreads()
    yield
    torch.set_num_threads(n)
    cv2.setNumThreads(m)
