"""``crackess report`` reads folders others wrote: what they name outside themselves is never
copied into the page, a malformed file is an error row and the page is still written, and a full
disk is a typed error naming the file."""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

import crackess.inspect.report as report_mod
from crackess import OutputError
from crackess._files import loads_strict
from crackess.cli.main import main
from crackess.inspect.folder import inspect_folder, read_manifest, source_fingerprint
from crackess.inspect.report import FILES_DIR, write_report

from .helpers import DarkPipe

GREEN = (0, 255, 0)          # BGR: the colour of the files no report may show


def _frame(y: int) -> np.ndarray:
    img = np.full((40, 60, 3), 200, np.uint8)
    cv2.line(img, (3, y), (57, y + 5), (10, 10, 10), 2)
    return img


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    base = tmp_path_factory.mktemp("untrusted")
    src = base / "in"
    src.mkdir()
    for name, y in (("a.png", 5), ("b.png", 20)):
        cv2.imwrite(str(src / name), _frame(y))
    out = base / "out"
    inspect_folder(DarkPipe(), src, out, progress=False)
    (out / "run.json").write_text(json.dumps({"folder": str(src), "settings": {"points": 4}, "weights": {}}))
    return out


@pytest.fixture
def run(run_dir, tmp_path):
    """A fresh copy of the small run, with its input folder beside it (``run.json`` names it)."""
    shutil.copytree(run_dir.parent / "in", tmp_path / "in")
    out = tmp_path / "out"
    shutil.copytree(run_dir, out)
    rec = json.loads((out / "run.json").read_text())
    (out / "run.json").write_text(json.dumps({**rec, "folder": str(tmp_path / "in")}))
    return out


def _rows(page: Path) -> dict[str, dict]:
    m = re.search(r'<script type="application/json" id="report-data">(.*?)</script>', page.read_text(), re.S)
    assert m
    return {r["image"]: r for r in json.loads(m.group(1))["rows"]}


def _green_views(out: Path) -> list[str]:
    found = []
    for p in sorted((out / FILES_DIR).rglob("*.jpg")):
        img = cv2.imread(str(p)).astype(int)
        if (np.abs(img - np.array(GREEN)).sum(2) < 60).mean() > 0.5:
            found.append(p.name)
    return found


# --------------------------------------------------------------------------- 13. nothing from elsewhere
def test_a_tampered_manifest_cannot_make_the_report_copy_files_from_elsewhere(run, tmp_path):
    secret = tmp_path / "secret"
    secret.mkdir()
    cv2.imwrite(str(secret / "x.png"), np.full((40, 60, 3), GREEN, np.uint8))
    rows = read_manifest(run / "manifest.jsonl")
    a = rows["a.png"]
    for f in ("mask", "overlay"):
        cv2.imwrite(str(secret / Path(a[f]).name), np.full((40, 60, 3), GREEN, np.uint8))
    shutil.copy(run / a["json"], secret / Path(a["json"]).name)
    outside = {f: f"../secret/{Path(a[f]).name}" for f in ("mask", "json", "overlay")}
    fp = source_fingerprint(secret / "x.png")
    (run / "results" / "link_overlay.png").symlink_to(secret / Path(a["overlay"]).name)
    tampered = [
        {**a, "image": "../secret/x.png", "source": fp},                           # the frame outside the input
        {**a, "image": str(secret / "x.png"), "source": fp},                       # an absolute frame
        {**a, "image": "rel.png", **outside},                                      # results outside the run
        {**a, "image": "abs.png", **{f: str(secret / Path(a[f]).name) for f in outside}},
        {**a, "image": "link.png", "overlay": "results/link_overlay.png"},       # a link out of the run
    ]
    with open(run / "manifest.jsonl", "a") as f:
        f.write("".join(json.dumps(r) + "\n" for r in tampered))
    info = write_report(run, progress=False)
    table = _rows(info.path)
    for r in tampered:
        row = table[r["image"]]
        assert row["status"] == "error" and ("outside" in row["error"] or "absolute" in row["error"]), row
    assert table["a.png"]["status"] == table["b.png"]["status"] == "ok"
    assert info.errors == len(tampered) and _green_views(run) == []


# --------------------------------------------------------------------------- 15. a full disk
def test_a_full_disk_during_the_report_is_a_typed_error_naming_the_file(run, monkeypatch, capsys):
    real = report_mod.atomic_write_bytes

    def full(name_part):
        def write(path, data):
            if name_part in str(path):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return real(path, data)
        return write

    monkeypatch.setattr(report_mod, "atomic_write_bytes", full("views"))
    with pytest.raises(OutputError, match=r"cannot write .*views.*No space left"):
        write_report(run, progress=False)
    monkeypatch.setattr(report_mod, "atomic_write_bytes", full("report.html"))
    assert main(["report", str(run), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "cannot write" in err and "report.html" in err and "unexpected" not in err


# --------------------------------------------------------------------------- 16. malformed files
RESULT_VARIANTS = {
    "a number": "5", "a list": "[]", "cracks a number": '{"cracks": 5}', "cracks of numbers": '{"cracks": [5]}',
    "no bbox": '{"cracks": [{"length_px": 1}]}', "bbox of text": '{"cracks": [{"bbox_xyxy": ["a", 0, 1, 1]}]}',
    "length text": '{"cracks": [{"bbox_xyxy": [0, 0, 5, 5], "length_px": "long"}]}',
    "width a list": '{"cracks": [{"bbox_xyxy": [0, 0, 5, 5], "max_width_px": [1]}]}',
    "scale text": '{"mm_per_px": "0.5", "cracks": []}', "no cracks": "{}",
    "NaN": '{"cracks": [{"bbox_xyxy": [0, 0, 5, 5], "length_px": NaN}]}', "not JSON": "{",
}


@pytest.mark.parametrize("variant", sorted(RESULT_VARIANTS))
def test_a_malformed_result_json_is_an_error_row_and_the_page_is_written(run, variant):
    a = read_manifest(run / "manifest.jsonl")["a.png"]
    (run / a["json"]).write_text(RESULT_VARIANTS[variant])
    info = write_report(run, progress=False)
    table = _rows(info.path)
    assert table["a.png"]["status"] == "error" and Path(a["json"]).name in table["a.png"]["error"]
    assert table["b.png"]["status"] == "ok" and info.errors == 1


@pytest.mark.parametrize("row_change", [{"mm_per_px": "0.5"}, {"mm_per_px": [1]}, {"mask": 5},
                                        {"json": None}, {"status": ["ok"]}])
def test_a_malformed_manifest_row_is_an_error_row(run, row_change):
    rows = read_manifest(run / "manifest.jsonl")
    rows["a.png"].update(row_change)
    (run / "manifest.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows.values()))
    info = write_report(run, progress=False)
    table = _rows(info.path)
    assert table["a.png"]["status"] == "error" and table["a.png"]["error"]
    assert table["b.png"]["status"] == "ok"


@pytest.mark.parametrize("text", ["5", "[1, 2]", '{"folder": 5, "settings": [], "weights": "x"}',
                                  '{"folder": "/nowhere", "settings": {"points": NaN}}', "{"])
def test_a_malformed_run_json_is_noted_and_the_page_is_written(run, text, capsys):
    (run / "run.json").write_text(text)
    info = write_report(run, progress=False)
    assert info.errors == 0 and info.frames == 2
    m = re.search(r'id="report-data">(.*?)</script>', info.path.read_text(), re.S)
    assert m
    details = loads_strict(m.group(1))["details"]                 # valid JSON: no NaN reached the page
    assert any("run.json" in n for n in details["notes"])        # the note says what was ignored
    assert main(["report", str(run), "--no-progress"]) == 0 and "note: run.json" in capsys.readouterr().out


def test_the_report_never_writes_through_a_link_out_of_the_run(run, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (run / FILES_DIR).symlink_to(elsewhere)
    with pytest.raises(OutputError, match="link out of"):
        write_report(run, progress=False)
    assert list(elsewhere.iterdir()) == []


# --------------------------------------------------------------------------- 7. a replaced photo
def test_a_photo_replaced_after_the_run_is_not_drawn_under_its_old_outlines(run):
    cv2.imwrite(str(run.parent / "in" / "a.png"), np.full((40, 60, 3), GREEN, np.uint8))
    info = write_report(run, progress=False)
    assert _green_views(run) == []                       # the view shows the run's own overlay instead
    assert _rows(info.path)["b.png"]["status"] == "ok"
