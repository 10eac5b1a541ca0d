"""crackess.runtime: the allocator settings of the ``crackess`` command."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from crackess import InputError
from crackess.runtime import TUNE_ENV, allocator_state, tune_allocator, tune_from_env

def _is_glibc_linux() -> bool:
    try:
        return sys.platform.startswith("linux") and (os.confstr("CS_GNU_LIBC_VERSION") or "").startswith("glibc")
    except (ValueError, OSError, AttributeError):     # musl, macOS, Windows: no such name
        return False


GLIBC_LINUX = _is_glibc_linux()

# A stream of freed and re-made 8 MB blocks, the size of a tile batch's activations: the bytes the
# kernel had to hand out afresh per round (a fresh process each, so the test process keeps its own
# settings). Bytes, not page faults: a kernel with transparent huge pages set to "always" fills 2 MB
# pages, 512 times fewer faults for the same fresh memory.
_PROBE = r"""
import ctypes, json, os, sys
import torch
from crackess.runtime import tune_allocator, allocator_state
mode = sys.argv[1]
tuned = tune_allocator() if mode == "tuned" else False
if mode == "mmap":                                     # every block from the kernel and back again
    ctypes.CDLL(None).mallopt(-3, 1 << 20)             # M_MMAP_THRESHOLD: 1 MiB
page = os.sysconf("SC_PAGE_SIZE")
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * page
fresh = 0
def make():
    global fresh
    before = rss()
    t = torch.ones(2 << 20)                           # written, so every page is resident
    fresh += max(0, rss() - before)
    return t
keep = [make() for _ in range(4)]                     # live activations around the churn
for _ in range(3):
    for _ in range(8):
        t = make(); del t
        keep.append(make()); del keep[0]
fresh = 0
for _ in range(20):
    for _ in range(8):
        t = make(); del t
        keep.append(make()); del keep[0]
print(json.dumps({"mode": mode, "tuned": tuned, "fresh_mib": fresh / 20 / 2**20, "state": allocator_state()}))
"""


def _probe(mode: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True,
                         env=env, timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not GLIBC_LINUX, reason="the allocator settings are glibc's")
def test_tuned_allocator_reuses_freed_blocks_instead_of_refaulting_them():
    tuned, control = _probe("tuned"), _probe("mmap")
    assert tuned["tuned"] is True and tuned["state"]["tuned"] is True
    assert "64 MiB" in tuned["state"]["reason"]
    # the control hands each of the round's 16 blocks back to the kernel: the probe sees refaults
    assert control["fresh_mib"] >= 64, control
    # tuned, the freed blocks stay in the heap and are reused: nothing new from the kernel
    assert tuned["fresh_mib"] < 1, (tuned, control)
    # The C library's own defaults sit in between, and where depends on the heap's layout (it varies
    # between runs with address randomisation) and on the kernel's huge pages: 0 to 21 MiB a round
    # here, so only `crackess bench speed`'s allocator rows, which time real frames, compare them.


@pytest.mark.parametrize("kwargs", [{"mmap_threshold_mib": 0}, {"trim_threshold_mib": -5},
                                    {"mmap_threshold_mib": 1.5}, {"trim_threshold_mib": True},
                                    {"mmap_threshold_mib": 1 << 20}])
def test_bad_thresholds_are_typed_errors(kwargs):
    with pytest.raises(InputError, match="threshold_mib"):
        tune_allocator(**kwargs)


@pytest.mark.parametrize("env, word", [({"MALLOC_MMAP_THRESHOLD_": "1000000"}, "MALLOC_MMAP_THRESHOLD_"),
                                       ({"MALLOC_TRIM_THRESHOLD_": "1000000"}, "MALLOC_TRIM_THRESHOLD_"),
                                       ({"GLIBC_TUNABLES": "glibc.malloc.mmap_threshold=1000000"}, "GLIBC_TUNABLES"),
                                       ({"LD_PRELOAD": "/usr/lib/libjemalloc.so.2"}, "jemalloc")])
def test_the_users_own_allocator_settings_are_left_alone(monkeypatch, env, word):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert tune_allocator() is False
    state = allocator_state()
    assert state["tuned"] is False and word in str(state["reason"])


def test_the_command_can_be_told_not_to_tune(monkeypatch):
    monkeypatch.setenv(TUNE_ENV, "0")
    assert tune_from_env() is False
    assert allocator_state() == {"tuned": False, "reason": f"{TUNE_ENV}=0"}


def test_the_console_command_runs_through_the_tuning_entry():
    out = subprocess.run([sys.executable, "-m", "crackess", "--version"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and out.stdout.startswith("crackess ")
