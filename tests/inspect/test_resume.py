"""Runs that tell the truth: a resume checks what it skips, one run has one set of settings,
inputs are only frames, and any file name works end to end."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from crackess import OutputError
from crackess.inspect.folder import (image_key, inspect_folder, key_path, list_images, read_manifest,
                                     run_differences, start_run)
from crackess.inspect.report import write_report

from .helpers import DarkPipe


def _frame(y: int) -> np.ndarray:
    img = np.full((80, 120, 3), 200, np.uint8)
    cv2.line(img, (5, y), (115, y + 10), (10, 10, 10), 3)
    return img


@pytest.fixture
def frames(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    for name, y in (("a.png", 10), ("b.png", 30), ("c.png", 50)):
        cv2.imwrite(str(src / name), _frame(y))
    return src


def _mask(out: Path, key: str) -> np.ndarray:
    row = read_manifest(out / "manifest.jsonl")[key]
    return cv2.imread(str(out / row["mask"]), cv2.IMREAD_GRAYSCALE) > 0


def test_resume_retries_failures_and_repairs_missing_and_changed_results(frames, tmp_path):
    out = tmp_path / "out"
    (frames / "late.png").write_bytes(b"\x89PNG\r\n\x1a\n half copied")      # still being copied
    c = inspect_folder(DarkPipe(), frames, out, progress=False)
    assert (c["ok"], c["error"]) == (3, 1)
    cv2.imwrite(str(frames / "late.png"), _frame(40))                         # the copy finished
    row_b = read_manifest(out / "manifest.jsonl")["b.png"]
    (out / row_b["json"]).unlink()                                            # a result file deleted
    old_c = _mask(out, "c.png")
    time.sleep(0.01)
    cv2.imwrite(str(frames / "c.png"), _frame(15))                            # a frame replaced by another photo
    c = inspect_folder(DarkPipe(), frames, out, progress=False)
    assert c["redone"] == {"failed before": 1, "result files missing": 1, "source changed": 1}
    assert (c["ok"], c["error"], c["skipped"]) == (3, 0, 1)
    rows = read_manifest(out / "manifest.jsonl")
    assert all(r["status"] == "ok" for r in rows.values()) and len(rows) == 4
    assert len((out / "manifest.jsonl").read_text().splitlines()) == 4       # one line per frame
    assert (out / row_b["json"]).is_file()
    new_c = _mask(out, "c.png")
    assert not np.array_equal(new_c, old_c) and np.array_equal(new_c, _frame(15).mean(2) < 60)
    # same size and time, other bytes: the content fingerprint sees it
    st = os.stat(frames / "a.png")
    data = bytearray((frames / "a.png").read_bytes())
    img = _frame(60)
    ok, enc = cv2.imencode(".png", img)
    if len(enc) == len(data):                                  # rarely the same size; then mutate one byte
        data = bytearray(enc.tobytes())
    else:
        data[-20] ^= 0xFF
    (frames / "a.png").write_bytes(bytes(data))
    os.utime(frames / "a.png", ns=(st.st_atime_ns, st.st_mtime_ns))
    c = inspect_folder(DarkPipe(), frames, out, progress=False)
    assert c["redone"] == {"source changed": 1}


def test_an_earlier_run_inside_the_input_is_not_inspected(frames):
    c1 = inspect_folder(DarkPipe(), frames, frames / "run1", progress=False)
    c2 = inspect_folder(DarkPipe(), frames, frames / "run2", progress=False)
    assert c1["total"] == c2["total"] == 3
    assert c2["skipped_run_folders"] == ["run1"]
    assert not any("run1" in str(p) for p in list_images(frames))


def test_a_file_name_that_is_not_utf8_works_end_to_end(frames, tmp_path):
    raw = os.fsencode(str(frames)) + b"/caf\xe9 50%.png"                  # Latin-1, as on an old share
    ok, enc = cv2.imencode(".png", _frame(20))
    with open(raw, "wb") as f:
        f.write(enc.tobytes())
    path = Path(os.fsdecode(raw))
    key = image_key(path, frames)
    assert key == "caf%E9 50%25.png" and key_path(key, frames) == path
    out = tmp_path / "out"
    c = inspect_folder(DarkPipe(), frames, out, progress=False)
    assert (c["ok"], c["error"]) == (4, 0)
    rows = read_manifest(out / "manifest.jsonl")
    assert rows[key]["status"] == "ok"
    (out / "summary.csv").read_text(encoding="utf-8")                       # valid UTF-8 throughout
    assert key in (out / "summary.csv").read_text(encoding="utf-8")
    (out / "run.json").write_text(json.dumps({"folder": "/" + image_key(frames, Path("/")), "settings": {}}))
    info = write_report(out, progress=False)
    page = info.path.read_text(encoding="utf-8")
    assert "caf%E9 50%25.png" in page and info.errors == 0
    assert inspect_folder(DarkPipe(), frames, out, progress=False)["skipped"] == 4


def test_one_run_has_one_scale(frames, tmp_path):
    out = tmp_path / "out"
    inspect_folder(DarkPipe(), frames, out, progress=False)
    with pytest.raises(OutputError, match="one run has one unit"):
        inspect_folder(DarkPipe(), frames, out, mm_per_px=0.5, progress=False)


def test_the_report_never_mixes_units(frames, tmp_path):
    out = tmp_path / "out"
    inspect_folder(DarkPipe(), frames, out, mm_per_px=0.5, progress=False)
    mm = write_report(out, progress=False).path.read_text(encoding="utf-8")
    assert "lengths and widths in mm" in mm
    # a folder an older version filled at two scales: the report falls back to pixels and says so
    rows = read_manifest(out / "manifest.jsonl")
    for r in rows.values():
        r.pop("mm_per_px", None)
    first = sorted(rows)[0]
    res = json.loads((out / rows[first]["json"]).read_text())
    res["mm_per_px"] = None
    for crack in res["cracks"]:
        for k in [k for k in crack if k.endswith("_mm") or k.endswith("_mm2")]:
            crack[k] = None
    (out / rows[first]["json"]).write_text(json.dumps(res))
    (out / "manifest.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows.values()))
    page = write_report(out, progress=False).path.read_text(encoding="utf-8")
    assert "some frames were measured without a mm scale" in page
    data = json.loads(page.split('id="report-data">', 1)[1].split("</script>", 1)[0])
    assert {r["unit"] for r in data["rows"]} == {"px"}


def test_start_run_refuses_other_settings_and_can_start_over(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    first = {"folder": "/in", "settings": {"points": 4, "device": "cpu"}, "weights": {"detector": "shipped"},
             "mm_per_px": None}
    assert start_run(out, first) is None
    (out / "manifest.jsonl").write_text('{"image": "a.png", "status": "ok"}\n')
    (out / "results").mkdir()
    assert start_run(out, {**first, "settings": {"points": 4, "device": "cuda"}}) is None   # device: volatile
    second = {**first, "settings": {"points": 0, "device": "cpu"}, "mm_per_px": 0.5}
    assert run_differences(first, second) == ["mm_per_px: None -> 0.5", "settings.points: 4 -> 0"]
    with pytest.raises(OutputError, match=r"settings.points: 4 -> 0.*--new-settings"):
        start_run(out, second)
    assert json.loads((out / "run.json").read_text())["settings"]["points"] == 4      # run.json left alone
    moved = start_run(out, second, new_settings=True)
    assert moved and (out / moved / "manifest.jsonl").is_file() and (out / moved / "results").is_dir()
    assert not (out / "manifest.jsonl").exists() and json.loads((out / "run.json").read_text())["mm_per_px"] == 0.5
    # results with no run.json to say how they were made are not adopted either
    other = tmp_path / "other"
    other.mkdir()
    (other / "manifest.jsonl").write_text("")
    assert start_run(other, first) is None                 # an empty manifest: another rank starting up
    (other / "run.json").unlink()
    (other / "manifest.jsonl").write_text('{"image": "a.png", "status": "ok"}\n')
    with pytest.raises(OutputError, match="no run.json"):
        start_run(other, first)
