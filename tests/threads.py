"""One thread-pinning helper for the tests (the CI machines have two shared cores)."""

from __future__ import annotations

import contextlib

import torch


@contextlib.contextmanager
def single_thread():
    """Run the block with one torch thread, then restore the count it had."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)
