"""Process-wide settings that make CPU inference faster: :func:`tune_allocator`.

PyTorch takes every activation from the C library's ``malloc``. glibc serves blocks above a
threshold (which it raises up to 32 MB as blocks are freed) with fresh pages from the kernel,
and gives the top of its heap back once more than twice that threshold is free there. The
pipeline's activations are a few MB to a few tens of MB (a batch of eight 256-pixel tiles), so in
a steady stream of frames most of them land on pages the kernel has just handed back and must
zero again: 13 000-47 000 page faults a 1920 x 1080 fp32 frame on the project's CPU. On a
2000 x 3500 frame the sliced detector's batch makes blocks of 64-256 MiB, above any threshold
glibc picks itself. With the thresholds fixed above those sizes (1 GiB by default), the same
memory is reused from frame to frame (a few faults a frame). ``crackess bench speed`` measures
it (its ``allocator`` rows; ``docs/benchmarks.md``).

The cost is memory that stays with the process: up to ``trim_threshold_mib`` of freed heap is
kept for the next frame instead of going back to the system, which is never more than the
largest frame needed (peak memory itself barely moves). That is why the library does not
do it on import; the ``crackess`` command does it at start-up, and a program that runs a
:class:`~crackess.Pipeline` over many frames can call :func:`tune_allocator` once itself.
"""

from __future__ import annotations

import ctypes
import os
import sys

from .errors import InputError

# mallopt() parameters (glibc's malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MAX_MIB = (2**31 - 1) >> 20
# Settings of the user's own that this module leaves alone
_USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
_OTHER_ALLOCATORS = ("jemalloc", "tcmalloc", "mimalloc")
#: Set to ``0`` to keep the C library's own allocator settings in the ``crackess`` command.
TUNE_ENV = "CRACKESS_TUNE_MALLOC"

_state: dict[str, object] = {"tuned": False, "reason": "tune_allocator() was not called"}


def _user_choice() -> str | None:
    """Why the allocator is the user's business here, or ``None``."""
    for name in _USER_SETTINGS:
        if name in os.environ:
            return f"{name} is set in the environment"
    if "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", ""):
        return "GLIBC_TUNABLES sets glibc.malloc tunables"
    preload = os.environ.get("LD_PRELOAD", "")
    for name in _OTHER_ALLOCATORS:
        if name in preload:
            return f"{name} is preloaded (LD_PRELOAD), so glibc's malloc is not the one in use"
    return None


def tune_allocator(mmap_threshold_mib: int = 1024, trim_threshold_mib: int = 1536) -> bool:
    """Fix glibc's ``malloc`` thresholds so that freed activations are reused, not refaulted.

    Args:
        mmap_threshold_mib: blocks at least this large come straight from the kernel (and go
            back to it when freed); smaller ones are reused from the heap. The default is above
            the largest activations of a 2000 x 3500 frame (the sliced detector's batch: blocks
            of 64-256 MiB, which a 64 MiB threshold faulted in again on every call).
        trim_threshold_mib: the most freed memory at the top of the heap kept for reuse. The
            heap never holds more than the largest frame needed, so what stays with the process
            is at most its peak working set.

    Returns ``True`` when the settings were applied; ``False`` (and nothing changes) on a C
    library other than glibc, or where the environment already chooses: ``MALLOC_*_`` variables,
    ``GLIBC_TUNABLES`` with malloc tunables, or jemalloc / tcmalloc / mimalloc in
    ``LD_PRELOAD``. :func:`allocator_state` says which. Safe to call more than once.
    """
    for name, v in (("mmap_threshold_mib", mmap_threshold_mib), ("trim_threshold_mib", trim_threshold_mib)):
        # mallopt() takes a C int of bytes: 2047 MiB is the most it can say
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= _MAX_MIB:
            raise InputError(f"{name} must be an integer number of MiB in [1, {_MAX_MIB}], got {v!r}")
    why = _user_choice()
    if why is None and not sys.platform.startswith("linux"):
        why = f"glibc's malloc is Linux-only (this is {sys.platform})"
    mallopt = None
    if why is None:
        try:
            libc = ctypes.CDLL(None)
            libc.gnu_get_libc_version       # glibc only (musl has mallopt as a no-op stub)
            mallopt = libc.mallopt
        except (OSError, AttributeError):
            why = "the C library is not glibc"
    if why is not None or mallopt is None:
        _state.update(tuned=False, reason=why)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # the mmap threshold first: setting either one turns glibc's moving threshold off, and a trim
    # threshold alone would leave every block above 128 KiB to the kernel (a million faults a frame)
    ok = (mallopt(_M_MMAP_THRESHOLD, mmap_threshold_mib << 20) == 1
          and mallopt(_M_TRIM_THRESHOLD, trim_threshold_mib << 20) == 1)
    _state.update(tuned=ok, reason=(f"mmap threshold {mmap_threshold_mib} MiB, trim threshold "
                                    f"{trim_threshold_mib} MiB" if ok else "glibc refused the settings"))
    return ok


def allocator_state() -> dict[str, object]:
    """``{"tuned": bool, "reason": str}``: whether :func:`tune_allocator` changed this process's
    allocator, and with what (or why not)."""
    return dict(_state)


def tune_from_env() -> bool:
    """:func:`tune_allocator` unless ``CRACKESS_TUNE_MALLOC=0`` (what the ``crackess`` command runs)."""
    if os.environ.get(TUNE_ENV, "1").strip() == "0":
        _state.update(tuned=False, reason=f"{TUNE_ENV}=0")
        return False
    return tune_allocator()


__all__ = ["tune_allocator", "allocator_state", "tune_from_env", "TUNE_ENV"]
