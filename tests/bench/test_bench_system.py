"""The system benchmarks (variants, speed, efficiency, memory) run in quick mode and write JSON + PNG.

Random small weights: the numbers are costs, not quality, and none is asserted. One smoke
run of ``speed`` covers every row; the committed reports in ``benchmarks/results/`` are the
schema its renderer is checked on.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from crackess.cli.main import main


# exports, training steps or full-frame runs: left out of `make test-fast`
pytestmark = pytest.mark.slow


def _report(path):
    rep = json.loads(path.read_text())
    assert rep["quick"] is True and "machine" in rep and rep["machine"]["cpu_cores_logical"] >= 1
    png = path.with_suffix(".png")
    assert png.exists() and cv2.imread(str(png)) is not None
    return rep


def test_variants_quick(tmp_path, data_dir, restore_threads):
    out = tmp_path / "variants.json"
    assert main(["bench", "variants", "--quick", "--random-weights", "--threads", "1", "--max-images", "2",
                 "--data-root", str(data_dir), "--json", str(out), "--no-progress"]) == 0
    rep = _report(out)
    assert set(rep["variants"]) == {"gt/0", "gt/4", "detector/0", "detector/4"}
    for v in rep["variants"].values():
        assert v["images"] == 2 and 0 <= v["dice_per_image"] <= 1 and v["fps"] > 0


def test_variants_detector_tiles_side_by_side(tmp_path, data_dir, restore_threads):
    out = tmp_path / "tiles.json"
    assert main(["bench", "variants", "--quick", "--random-weights", "--threads", "1", "--max-images", "1",
                 "--prompts", "detector", "--points", "0", "--det-tile", "0", "64", "--data-root", str(data_dir),
                 "--json", str(out), "--no-progress"]) == 0
    rep = _report(out)
    assert set(rep["variants"]) == {"d0/detector/0", "d64/detector/0"}
    assert [rep["variants"][k]["det_tile"] for k in ("d0/detector/0", "d64/detector/0")] == [0, 64]
    assert all(0 <= v["box_recall"] <= 1 or v["box_recall"] != v["box_recall"] for v in rep["variants"].values())


def test_variants_detector_overlaps_side_by_side(tmp_path, data_dir, restore_threads, capsys):
    out = tmp_path / "overlaps.json"
    assert main(["bench", "variants", "--quick", "--random-weights", "--threads", "1", "--max-images", "1",
                 "--prompts", "detector", "--points", "0", "--det-tile", "64", "--det-overlap", "0", "0.5",
                 "--data-root", str(data_dir), "--json", str(out), "--no-progress"]) == 0
    v = _report(out)["variants"]
    assert set(v) == {"o0/detector/0", "o0.5/detector/0"}
    assert [v[k]["det_overlap"] for k in ("o0/detector/0", "o0.5/detector/0")] == [0.0, 0.5]
    assert 1 < v["o0/detector/0"]["det_tiles_per_frame"] < v["o0.5/detector/0"]["det_tiles_per_frame"]
    capsys.readouterr()
    assert main(["bench", "variants", "--quick", "--random-weights", "--max-images", "1", "--det-overlap", "0.9",
                 "--data-root", str(data_dir), "--json", str(tmp_path / "bad.json"), "--no-progress"]) != 0
    assert "det_overlap" in capsys.readouterr().err
    assert not (tmp_path / "bad.json").exists()


def test_variants_layouts_and_thin_crack_columns(tmp_path, data_dir, restore_threads):
    """Both layouts side by side on a full 1920 x 1080 frame, with the width ratio, component recall and
    per-stage times in every row."""
    out = tmp_path / "v.json"
    assert main(["bench", "variants", "--quick", "--random-weights", "--threads", "1", "--max-images", "1",
                 "--data", "nha12d_dev:val", "--prompts", "gt", "--points", "0", "--layout", "native", "paper",
                 "--data-root", str(data_dir), "--json", str(out), "--no-progress"]) == 0
    rep = _report(out)
    assert set(rep["variants"]) == {"native/gt/0", "paper/gt/0"} and rep["layouts"] == ["native", "paper"]
    for v in rep["variants"].values():
        assert {"width_ratio", "component_recall", "stage_s"} <= set(v)
        assert set(v["stage_s"]) >= {"detect", "segment", "paste"}


def test_variants_mask_thresholds_side_by_side(tmp_path, data_dir, restore_threads, capsys):
    out = tmp_path / "t.json"
    assert main(["bench", "variants", "--quick", "--random-weights", "--threads", "1", "--max-images", "2",
                 "--prompts", "gt", "--points", "0", "--mask-threshold", "-19", "19", "--data-root", str(data_dir),
                 "--json", str(out), "--no-progress"]) == 0
    rep = _report(out)
    assert set(rep["variants"]) == {"t-19/gt/0", "t19/gt/0"} and rep["mask_thresholds"] == [-19.0, 19.0]
    lo, hi = rep["variants"]["t-19/gt/0"], rep["variants"]["t19/gt/0"]
    assert lo["mask_threshold"] == -19.0 and hi["mask_threshold"] == 19.0
    assert lo["recall_per_image"] >= hi["recall_per_image"]      # a lower threshold never marks fewer pixels
    assert lo["recall_per_image"] > 0.5
    assert main(["bench", "variants", "--quick", "--random-weights", "--mask-threshold", "nan",
                 "--data-root", str(data_dir), "--no-progress"]) == 1
    assert "mask thresholds" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["bench", "variants", "--quick", "--weights", str(tmp_path / "empty"), "--data-root", str(data_dir),
                 "--no-progress"]) == 1
    assert "weights not found" in capsys.readouterr().err


def test_oracle_quick(tmp_path, data_dir, restore_threads):
    out = tmp_path / "oracle.json"
    assert main(["bench", "oracle", "--quick", "--random-weights", "--threads", "1", "--data-root", str(data_dir),
                 "--json", str(out)]) == 0
    rep = _report(out)
    assert rep["crops"] >= 1 and 0 <= rep["dice_box"] <= 1 and 0 <= rep["dice_oracle"] <= 1


#: a row family of the speed report: its key, and how its rows begin in the rendered table
SPEED_FAMILIES = {
    "cmrm4_over_none": "CMRM-4 over no-CMRM", "ort_over_eager_runs": "ONNX Runtime single graph over eager",
    "tensor_cmrm_over_reference": "tensor CMRM", "cmrm_engine_over_reference": "pipeline CMRM engine",
    "segmenter_over_sam_vit_b": "EdgeSAM over SAM ViT-B", "survey": "survey frame", "boxes": "pipeline time by box count",
    "allocator": "survey frame", "allocator_stitched": "stitched frame", "graph_chunks": "graph ",
    "graph_parts": "the graph's parts alone", "ort_session": "graph ", "memory": "peak RSS",
    "graph_exporters": "graph ",
}
RESULTS = Path(__file__).resolve().parents[2] / "benchmarks" / "results"


def _speed_rows(rep: dict) -> list[str]:
    from benchmarks.harness import speed

    ratios = speed.tables(rep)[0]
    return [r[0] for r in ratios.rows]


def _check_speed_schema(rep: dict) -> None:
    """Every row family the report holds renders at least one row, in text and in Markdown alike."""
    from benchmarks.harness import speed

    rows = _speed_rows(rep)
    for key, prefix in SPEED_FAMILIES.items():
        if rep.get(key):
            assert any(r.startswith(prefix) for r in rows), (key, rows)
    text, md = speed.table(rep), "\n".join(t.markdown() for t in speed.tables(rep))
    for r in rows:
        assert r in text and f"| {r} |" in md
    for t in rep.get("targets", []):
        assert t["name"] in text and t["name"] in md


def test_speed_quick_runs_every_row_with_the_canned_reports_schema(tmp_path, data_dir, restore_threads):
    """One smoke run of every row (random weights, tiny frames): it finishes, writes its report and
    plot, and the report has the shape of the committed ones, which the renderer reads."""
    out = tmp_path / "speed.json"
    # the memory row has a test of its own (a fresh process of a large frame), the reference row is one
    # call, and the exporters row shares graph_chunks' protocol (its torch.export graph is tests/export's)
    skip = {"memory", "reference", "graph_exporters"}
    assert main(["bench", "speed", "--quick", "--random-weights", "--threads", "1", "--skip", *sorted(skip),
                 "--data-root", str(data_dir), "--json", str(out)]) == 0
    rep = _report(out)
    assert rep["device"] == "cpu" and rep["skipped"] == {} and rep["ort_providers"] == ["CPUExecutionProvider"]
    left_out = {"memory", "tensor_cmrm_over_reference", "cmrm_engine_over_reference", "graph_exporters"}
    assert not left_out & set(rep)
    canned = [json.loads((RESULTS / f"{n}.json").read_text()) for n in ("speed", "speed_graph", "speed_exporters")]
    for key in set(SPEED_FAMILIES) - left_out:
        assert rep.get(key), key                       # every family ran, with at least the canned fields
        have = [c[key] for c in canned if key in c]
        assert have, f"no committed report holds {key}"
        fresh = rep[key][0] if isinstance(rep[key], list) else rep[key]
        old = have[0][0] if isinstance(have[0], list) else have[0]
        assert set(old) <= set(fresh), (key, set(old) - set(fresh))
    _check_speed_schema(rep)
    o = rep["ort_over_eager_runs"][0]                  # both sides returned the same result
    assert o["mask_iou_ort_vs_eager"] >= 0.99 and o["boxes_found_eager"] == o["boxes_found_ort"]
    assert all(g["masks_equal"] for g in rep["graph_chunks"])
    assert {t["name"] for t in rep["targets"]} >= {"16 jittered boxes / 1 box"}


@pytest.mark.parametrize("name", sorted(p.stem for p in RESULTS.glob("*.json")))
def test_every_committed_report_renders(name):
    """``RESULTS.md`` and the text table come from the same tables; every committed report renders
    through both, and every row family of a speed report shows up."""
    from benchmarks.harness import cmrm, efficiency, memory, oracle, speed, variants
    from benchmarks.harness.render import markdown, text

    rep = json.loads((RESULTS / f"{name}.json").read_text())
    mod = {"variants": variants, "speed": speed, "oracle": oracle, "efficiency": efficiency, "memory": memory,
           "cmrm": cmrm}.get(rep["benchmark"])
    if mod is None:                      # morphology: its own table, not in RESULTS.md
        return
    tables = mod.tables(rep)
    md = markdown(tables).splitlines()
    assert text(tables) and sum(line.startswith("|---") for line in md) == sum(bool(t.rows) for t in tables)
    if rep["benchmark"] == "speed":
        _check_speed_schema(rep)
    if rep["benchmark"] == "variants":   # one row per variant, with its Dice in bold
        (t,) = tables
        assert len(t.rows) == len(rep["variants"]) and t.header[t.bold] == "Dice"


def test_results_md_is_the_committed_reports():
    """``benchmarks/RESULTS.md`` is what ``make_results.py`` writes from ``benchmarks/results/``."""
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "R.md"
        subprocess.run([sys.executable, str(RESULTS.parent / "make_results.py"), "--out", str(out)], check=True,
                       capture_output=True)
        assert out.read_text() == (RESULTS.parent / "RESULTS.md").read_text()


def test_graph_parts_time_each_runtime_on_the_same_part(restore_threads):
    """The graph_parts protocol on a small part: exported, run in a worker a few rows a turn, taking
    turns with the eager calls, the outputs compared (the real parts' exports are tests/export's)."""
    import torch

    from benchmarks.harness import graph_parts

    conv = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, padding=1), torch.nn.ReLU()).eval()
    x = torch.randn(5, 3, 24, 24)
    (part,) = graph_parts.compare({"conv": conv}, {"conv": conv}, {"conv": (x,)}, {"conv": 2}, repeats=3, warmup=1,
                                  threads=1, dev=torch.device("cpu")).values()
    assert part["batch"] == 5 and part["ort_turn"] == 2          # three turns, the last one row
    assert part["eager"]["repeats"] == part["ort"]["repeats"] == 3 and min(part["ort"]["samples_s"]) > 0
    assert part["max_abs_diff"] < 1e-5 < part["max_abs_output"]


def test_graph_parts_inputs_fit_the_pipelines_modules():
    """Each part's random inputs have the shapes its module takes, the head's included, and the
    eager side runs the head a few tiles a call as the pipeline does on a CPU."""
    import torch

    from benchmarks.harness import graph_parts
    from benchmarks.harness.system import build_models, make_pipeline
    from crackess.segment import HRMaskHead

    pipe = make_pipeline(build_models(random_weights=True), 0, initial_mask=False, hr_head=HRMaskHead())
    inputs, mods = graph_parts.part_inputs(pipe, 2, 3), graph_parts.part_modules(pipe)
    assert set(inputs) == set(mods) == {"detector", "encoder", "decoder", "head"}
    s = pipe.core.segmenter.img_size
    for name, args in inputs.items():
        out = graph_parts._eager_call(name, mods[name], args, torch.device("cpu"))()
        assert out.shape[0] == (2 if name == "detector" else 3), name
    assert out.shape == (3, 1, s, s)                              # the head: full-resolution logits


def test_speed_targets_say_which_are_met():
    from benchmarks.harness.speed import targets

    rep = {"ort_over_eager_runs": [{"frame_hw": [1080, 1920], "points": 0, "ratio": 1.1, "mask_iou_ort_vs_eager": 1.0},
                                   {"frame_hw": [1080, 1920], "points": 4, "ratio": 1.05,
                                    "mask_iou_ort_vs_eager": 0.98}],
           "boxes": {"jittered": {"boxes": 16, "ratio": 1.2}},
           "memory": {"frame_hw": [2000, 3500], "points": 4, "peak_mib": 1500.0, "after_load_mib": 400.0}}
    got = {t["name"]: t["met"] for t in targets(rep)}
    assert got == {"1080x1920 graph / eager, 0 points": False, "1080x1920 graph mask IoU, 0 points": True,
                   "1080x1920 graph / eager, 4 points": True, "1080x1920 graph mask IoU, 4 points": False,
                   "16 jittered boxes / 1 box": True,
                   "peak RSS (MB), 2000x3500, 4 points": False}            # 1500 MiB is 1573 MB


def test_the_peer_network_keeps_the_frame_size():
    import torch

    from benchmarks.harness.peers import UNetVGG16

    with torch.no_grad():
        y = UNetVGG16(f=4).eval()(torch.zeros(1, 3, 64, 96))
    assert tuple(y.shape) == (1, 1, 64, 96)
    assert sum(m.out_channels == 512 for m in UNetVGG16().encoder.modules() if isinstance(m, torch.nn.Conv2d)) == 6


def test_efficiency_quick(tmp_path, restore_threads):
    out = tmp_path / "eff.json"
    assert main(["bench", "efficiency", "--quick", "--threads", "1", "--profile", "--json", str(out)]) == 0
    rep = _report(out)
    assert rep["encoder_gflop"] > 1 and 0 < rep["fraction_of_peak"] < 5 and 0 < rep["fraction_of_peak_contiguous"] < 5
    assert rep["encoder_channels_last"]["median_s"] > 0
    assert "aten::" in rep["profile_table"]                         # the operator table of one pass
    from crackess.pipeline.precision import cpu_has_bf16

    if cpu_has_bf16():
        assert rep["encoder_bf16"]["median_s"] > 0 and rep["bf16_skipped"] is None
        assert 0 < rep["bf16_relative_error"] < 0.05                 # bf16 ran, and stayed close
    else:
        assert rep["encoder_bf16"] is None and "bf16" in rep["bf16_skipped"]


def test_memory_quick(tmp_path, restore_threads):
    out = tmp_path / "mem.json"
    assert main(["bench", "memory", "--quick", "--random-weights", "--threads", "1", "--json", str(out)]) == 0
    rep = _report(out)
    (v,) = rep["variants"].values()
    assert v["peak_mib"] >= v["after_load_mib"] > 50


def test_the_memory_probe_reports_its_own_peak_not_its_parents(restore_threads):
    import resource

    import numpy as np

    from benchmarks.harness import memory

    big = np.ones(2 ** 30, np.uint8)          # 1 GiB touched here, in the parent
    parent = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    del big
    (v,) = memory.run(quick=True, random_weights=True, threads=1)["variants"].values()
    # a quick probe (random weights, 400 x 700, about 0.5 GiB) stays below a parent that held 1 GiB more
    assert v["peak_mib"] < parent - 256, (v["peak_mib"], parent)


def test_graph_workers_report_their_own_peak_not_their_parents():
    """The ORT probes and workers read VmHWM: ru_maxrss survives exec, so a child of the large bench
    process would report the bench's peak whenever its own is lower."""
    import resource
    import subprocess
    import sys

    import numpy as np

    from benchmarks.harness.common import PEAK_SOURCE

    big = np.ones(2 ** 30, np.uint8)
    parent = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = subprocess.run([sys.executable, "-c", PEAK_SOURCE + "print(peak_mib())"], capture_output=True, text=True,
                         check=True)
    del big
    assert 0 < float(out.stdout) < parent - 512, (out.stdout, parent)


def test_bad_json_folder_is_refused_before_work(tmp_path, capsys):
    rc = main(["bench", "efficiency", "--quick", "--json", str(tmp_path / "missing" / "x.json")])
    assert rc != 0


def test_variants_precisions_side_by_side(tmp_path, data_dir, restore_threads, capsys, monkeypatch):
    from crackess.pipeline import precision as prec

    out = tmp_path / "p.json"
    args = ["bench", "variants", "--quick", "--random-weights", "--threads", "1", "--max-images", "2", "--prompts",
            "gt", "--points", "0", "--precision", "fp32", "bf16", "--data-root", str(data_dir), "--no-progress"]
    if prec.cpu_has_bf16():
        assert main([*args, "--json", str(out)]) == 0
        rep = _report(out)
        assert set(rep["variants"]) == {"fp32/gt/0", "bf16/gt/0"} and rep["precisions"] == ["fp32", "bf16"]
        a, b = rep["variants"]["fp32/gt/0"], rep["variants"]["bf16/gt/0"]
        assert a["dtype"] == "fp32" and b["dtype"] == "bf16"
        assert abs(a["dice_per_image"] - b["dice_per_image"]) < 0.05
    monkeypatch.setattr(prec, "_cpu_flags", lambda: frozenset({"avx2"}))
    capsys.readouterr()
    assert main(args) == 1
    assert "precision='bf16' refused" in capsys.readouterr().err


def test_alternating_timer_takes_turns():
    import torch

    from benchmarks.harness.common import time_alternating

    calls: list[str] = []
    out = time_alternating({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, torch.device("cpu"),
                           rounds=2, warmup=1)
    assert calls == ["a", "b"] + ["a", "b"] * 2
    assert [len(t.samples) for t in out.values()] == [2, 2] and out["a"].warmup == 1


def test_op_classes_of_profiler_keys():
    from benchmarks.harness.speed import op_class_of
    assert op_class_of("aten::mkldnn_convolution") == op_class_of("aten::_convolution") == "convolution"
    assert op_class_of("aten::addmm") == op_class_of("aten::bmm") == op_class_of("aten::mm") == "matmul"
    for key in ("aten::gelu", "aten::add", "aten::copy_", "aten::upsample_bilinear2d", "aten::mul"):
        assert op_class_of(key) == "other"


def test_ort_worker_reports_why_it_stopped(tmp_path):
    import numpy as np
    import pytest

    from benchmarks.harness.ort_session import OrtWorker

    import tempfile
    from pathlib import Path

    def folders() -> set[Path]:
        return set(Path(tempfile.gettempdir()).glob("crackess-ort-worker-*"))

    before = folders()
    with pytest.raises(RuntimeError, match="ORT worker stopped.*not found"):
        OrtWorker(tmp_path / "missing.onnx", np.zeros((8, 8, 3), np.uint8), 1)
    assert folders() == before                  # its frame and folder are gone too


def test_speed_device_and_provider_are_refused_before_any_work(monkeypatch, capsys):
    import onnxruntime as ort
    import torch

    from benchmarks.harness import speed

    def no_work(*a, **k):
        raise AssertionError("the models were built before the arguments were checked")

    monkeypatch.setattr(speed, "build_models", no_work)
    base = ["bench", "speed", "--quick", "--random-weights", "--threads", "1"]
    assert main(base + ["--device", "tpu"]) == 1
    assert "device must be cpu, cuda or cuda:N, got 'tpu'" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main(base + ["--device", "cuda"]) == 1
        assert "sees no CUDA device" in capsys.readouterr().err
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        assert main(base + ["--ort-provider", "cuda"]) == 1
        err = capsys.readouterr().err
        assert "needs CUDAExecutionProvider" in err and "--skip ort" in err
        # without graph rows the provider does not matter
        assert speed.ort_providers("cpu", torch.device("cpu")) == ["CPUExecutionProvider"]


def test_speed_on_a_gpu_leaves_out_the_cpu_process_rows_and_says_so():
    import pytest
    import torch

    from benchmarks.harness.speed import CPU_ONLY_ROWS, device_skips, ort_providers, table
    from crackess.errors import InputError

    assert device_skips(torch.device("cpu")) == {}
    gpu = device_skips(torch.device("cuda"), skip=("memory",))
    assert set(gpu) == set(CPU_ONLY_ROWS) - {"memory"} and all("not a cuda measurement" in v for v in gpu.values())
    with pytest.raises(InputError, match="ort_provider must be one of"):
        ort_providers("tensorrt", torch.device("cpu"))
    assert ort_providers(None, torch.device("cpu")) == ["CPUExecutionProvider"]
    text = table({"weights": "random", "img_size": 64, "threads": 1, "repeats": 1, "device": "cuda:0",
                  "ort_providers": ["CUDAExecutionProvider", "CPUExecutionProvider"], "skipped": gpu})
    assert "eager on cuda:0, graph on CUDAExecutionProvider" in text.splitlines()[0]
    assert sum("left out" in line for line in text.splitlines()) == len(gpu)


def test_reports_say_when_the_measured_code_differs_from_its_commit(monkeypatch):
    import subprocess

    import torch

    from benchmarks.harness import common

    calls = []

    def fake_git(*args):
        calls.append(args)
        return subprocess.CompletedProcess(args, 0, stdout=fake_git.out, stderr="")

    monkeypatch.setattr(common, "_git", fake_git)
    fake_git.out = " M crackess/pipeline/chain.py\n"
    assert common.code_modified("crackess", "benchmarks/harness") is True
    assert calls[-1][-3:] == ("--", "crackess", "benchmarks/harness")
    fake_git.out = ""
    assert common.code_modified("crackess") is False
    m = common.describe_machine(torch.device("cpu"))
    assert m["code_modified_since_commit"] is False and m["refine_code_modified_since_commit"] is False
    monkeypatch.setattr(common, "_git", lambda *a: None)            # not a git checkout
    assert common.code_modified("crackess") is None
    monkeypatch.setattr(common, "_git", lambda *a: subprocess.CompletedProcess(a, 128, "", "fatal"))
    assert common.code_modified("crackess") is None
