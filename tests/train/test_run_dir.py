"""A run folder at the start of a run: the temporary files of a killed write are removed, nothing else."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

from crackess._files import atomic_write_bytes, remove_stale_temps
from crackess.train.common import prepare_run_dir

# a child that starts an atomic write of 64 MB and is killed inside it (SIGKILL: no cleanup runs)
_KILLED_WRITER = r"""
import os, signal, sys
import crackess._files as files
def die(fd):
    os.kill(os.getpid(), signal.SIGKILL)
files.os.fsync = die
files.atomic_write_bytes(sys.argv[1], b"x" * (64 << 20))
"""


def test_a_killed_write_leaves_a_temp_file_and_the_next_run_removes_it(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    atomic_write_bytes(run / "last.pt", b"the previous checkpoint")
    out = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(run / "last.pt")], capture_output=True)
    assert out.returncode == -signal.SIGKILL
    temps = [p for p in run.iterdir() if p.name.endswith(".tmp")]
    assert len(temps) == 1 and temps[0].name.startswith(".last.pt.") and temps[0].stat().st_size > 0
    said: list[str] = []
    assert prepare_run_dir(run, said.append) == run
    assert sorted(p.name for p in run.iterdir()) == ["last.pt"]
    assert (run / "last.pt").read_bytes() == b"the previous checkpoint"
    assert len(said) == 1 and "1 temporary file" in said[0]


def test_only_the_atomic_writes_own_temp_names_are_removed(tmp_path):
    keep = ["notes.tmp", ".hidden.tmp", "last.pt", ".last.pt.short.tmp", "a.last.pt.abcdefgh.tmp"]
    for name in keep:
        (tmp_path / name).write_text("mine")
    (tmp_path / ".dir.abcdefgh.tmp").mkdir()
    os.symlink(tmp_path / "last.pt", tmp_path / ".link.abcdefgh.tmp")
    (tmp_path / ".metrics.json.k2_9zQx1.tmp").write_text("torn")
    gone = remove_stale_temps(tmp_path)
    assert [p.name for p in gone] == [".metrics.json.k2_9zQx1.tmp"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(keep + [".dir.abcdefgh.tmp", ".link.abcdefgh.tmp"])
    assert remove_stale_temps(tmp_path / "missing") == []
