"""The GPU check's pack and script: the pack holds exactly the frames the checks read, opens as the
same datasets, and never replaces a folder it did not make; the script refuses to start without it."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from benchmarks.device_pack import WANTED, main, pack
from crackess.data.datasets import open_dataset
from crackess.errors import DataError

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "device_check.sh"


def test_the_pack_opens_as_the_same_splits(tmp_path, data_dir):
    counts = pack(tmp_path / "pack", data_dir)
    root = tmp_path / "pack" / "shared" / "data"
    assert set(counts) == set(WANTED) == {p.name for p in root.iterdir()}
    for name, splits in WANTED.items():
        for split, first in splits.items():
            full = open_dataset(f"{name}:{split}", data_root=data_dir)
            packed = open_dataset(f"{name}:{split}", data_root=root)
            n = len(full) if first is None else min(first, len(full))
            assert len(packed) == n
            for i in (0, n - 1):     # the same pictures, in the same order
                a, b = full[i], packed[i]
                assert (a.image == b.image).all() and (a.mask == b.mask).all()
        assert (root / name / "SOURCE.txt").is_file()
        images = {p.stem for p in (root / name / "images").iterdir()}
        assert len(images) == counts[name] and images == {p.stem for p in (root / name / "masks").iterdir()}
    # a second pack replaces the first
    assert pack(tmp_path / "pack", data_dir) == counts


def test_the_pack_never_replaces_a_folder_it_did_not_make(tmp_path, data_dir, capsys):
    other = tmp_path / "work"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(DataError, match="is not a device pack"):
        pack(other, data_dir)
    assert (other / "notes.txt").read_text() == "keep me"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["--data-root", str(empty), "--out", str(tmp_path / "p2")]) == 1
    assert "set 'uav_crack_kaggle' not found" in capsys.readouterr().err


def test_the_check_script_refuses_to_start_without_a_pack(tmp_path):
    assert subprocess.run(["bash", "-n", str(SCRIPT)]).returncode == 0
    out = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "out")], capture_output=True, text=True, timeout=60,
                         env={"PATH": "/usr/bin:/bin", "CHECK_PACK": str(tmp_path / "missing")})
    assert out.returncode == 2 and "device_pack" in out.stderr
    assert "device_pack" in (tmp_path / "out" / "log.txt").read_text()
