"""The benchmarks run end to end in quick mode and report what the README promises.

Tiny settings keep each test well under 30 s on a busy 2-core machine; the
numbers themselves are not checked, only the report's keys, the agreement
with the reference and the exactness flags.
"""

from __future__ import annotations

import json

import pytest

from crackess.cli.main import main



def test_bench_cmrm_quick_json(tmp_path, data_dir, restore_threads, capsys):
    out = tmp_path / "cmrm.json"
    rc = main(["bench", "cmrm", "--quick", "--batch", "2", "--size", "128", "--repeats", "1", "--warmup", "0",
               "--data-root", str(data_dir), "--json", str(out)])
    assert rc == 0
    rep = json.loads(out.read_text())
    for key in ("agreement_rate", "tensor_agreement_rate", "speedup_vs_reference", "tensor_speedup_vs_reference",
                "engine", "batch", "variants", "steps_4_points", "cc_rounds", "machine", "quick", "repeats",
                "kernel_sizes"):
        assert key in rep, key
    assert rep["batch"] == 2 and rep["quick"] is True and rep["size"] == 128
    assert rep["engine"] == "opencv"                    # what cmrm_engine="auto" runs on a CPU
    assert rep["agreement_rate"] == 1.0 and rep["tensor_agreement_rate"] == 1.0, rep["disagreements"]
    assert set(rep["variants"]) == {"2", "4", "6"}
    for v in rep["variants"].values():
        assert v["tensor"]["median_s"] > 0 and v["reference"]["median_s"] > 0 and v["auto_engine"]["median_s"] > 0
    v4 = rep["variants"]["4"]
    assert rep["speedup_vs_reference"] == pytest.approx(v4["reference"]["median_s"] / v4["auto_engine"]["median_s"])
    assert rep["tensor_speedup_vs_reference"] == pytest.approx(
        v4["reference"]["median_s"] / v4["tensor"]["median_s"])
    for step in ("erosion", "connected_components", "component_table_incl_cc", "slices", "selection"):
        assert rep["steps_4_points"][step]["median_s"] > 0
    assert len(rep["cc_rounds"]["per_map"]) == 4 and rep["cc_rounds"]["max"] >= 0
    for key in ("cpu_model", "cpu_cores_usable", "torch", "torch_num_threads", "device", "date_utc"):
        assert key in rep["machine"], key
    assert rep["machine"]["torch_num_threads"] == 1
    assert "agreement_rate" in capsys.readouterr().out


def test_bench_morphology_quick_exact(tmp_path, data_dir, restore_threads):
    out = tmp_path / "morph.json"
    rc = main(["bench", "morphology", "--quick", "--no-memory", "--kernels", "3", "7", "--repeats", "1",
               "--data-root", str(data_dir), "--json", str(out)])
    assert rc == 0
    rep = json.loads(out.read_text())
    engines = {"kornia-unfold", "kornia-convolution", "kornia-shift", "conv2d-count", "crackess"}
    assert set(rep["exact_by_engine"]) == engines
    assert rep["all_exact"] is True, [c for c in rep["cells"] if not c.get("exact", True)]
    assert all(c["mismatched_pixels"] == 0 for c in rep["cells"])
    assert len(rep["cells"]) == len(engines) * 2
    exported = {o["engine"]: o for o in rep["onnx"] if o["kernel"] == 7}
    assert set(exported) == engines
    for name in ("crackess", "conv2d-count"):
        assert exported[name]["exported"] and exported[name]["bytes"] > 0 and exported[name]["ort_exact"]


def test_bench_memory_probe_reports_growth():
    from benchmarks.harness.morphology import measure_memory

    rep = measure_memory("kornia-unfold", 2, 128, 15)  # (2, 1, 128, 128, 15, 15) float32 windows: ~29 MiB
    assert "error" not in rep, rep
    assert rep["peak_rss_delta_mib"] > 20


@pytest.mark.parametrize("argv, msg", [
    (["bench", "cmrm", "--batch", "0"], "--batch"),
    (["bench", "cmrm", "--device", "tpu"], "--device"),
    (["bench", "cmrm", "--size", "8"], "--size"),
    (["bench", "morphology", "--kernels", "4"], "--kernels"),
    (["bench", "morphology", "--engines", "nope"], "engine"),
])
def test_bad_cli_input_is_a_clear_error(argv, msg, capsys, restore_threads):
    assert main(argv) == 1
    assert msg in capsys.readouterr().err


def test_missing_data_root_is_a_data_error(tmp_path, capsys):
    assert main(["bench", "cmrm", "--quick", "--data-root", str(tmp_path)]) == 1
    assert "masks" in capsys.readouterr().err


def test_the_harness_docstring_names_every_bench_subcommand():
    import argparse

    import benchmarks.harness as harness
    from crackess.cli import cmd_bench

    parser = argparse.ArgumentParser()
    cmd_bench.register(parser.add_subparsers())
    bench = parser._subparsers._group_actions[0].choices["bench"]
    names = set(bench._subparsers._group_actions[0].choices)
    assert names >= {"variants", "speed", "oracle", "cmrm", "morphology"}
    assert all(f"``{n}``" in (harness.__doc__ or "") for n in names), names
