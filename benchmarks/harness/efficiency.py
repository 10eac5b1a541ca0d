"""``crackess bench efficiency``: EdgeSAM encoder GFLOP/s against the machine's measured matmul peak,
in each layout and precision the pipeline can run it, side by side in one process.

FLOPs are counted with ``torch.utils.flop_counter`` on one forward pass
(multiply and add counted as two). The peak is the best of several large
square matmuls on the same threads (fp32, and bf16 where the CPU has native
bf16). Rows:

* ``encoder``: fp32, contiguous (NCHW) tensors: a plain module call;
* ``encoder_channels_last``: fp32, channels-last weights and input: what
  :class:`~crackess.Pipeline` runs (``fraction_of_peak`` is this row's);
* ``encoder_bf16``: bf16 autocast, channels-last: ``precision="bf16"``
  (``None`` with ``bf16_skipped`` where the CPU lacks native bf16).

``bf16_speedup_over_fp32`` = channels-last fp32 median / bf16 median.
``--profile`` adds the profiler's operator table for the fp32 pipeline
layout (``profile_table``), to see where the encoder loses time.
"""

from __future__ import annotations

import copy
import time
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from crackess.layers.common import to_channels_last
from crackess.pipeline.precision import bf16_support
from crackess.segment import EdgeSAM

from .render import Table, text
from .common import check_json_path, describe_machine, set_threads, time_call
from .system import bar_chart_png, finish

FULL: dict[str, Any] = {"img_size": 1024, "repeats": 5, "warmup": 2, "matmul_n": (1024, 2048, 3072)}
QUICK: dict[str, Any] = {"img_size": 256, "repeats": 2, "warmup": 1, "matmul_n": (512, 1024)}


def count_flops(module, x) -> int:
    with torch.inference_mode(), FlopCounterMode(display=False) as fc:
        module(x)
    return int(fc.get_total_flops())


def matmul_peak(sizes, repeats: int, dev, dtype=torch.float32) -> dict:
    best, rows = 0.0, {}
    for n in sizes:
        a, b = torch.randn(n, n, device=dev, dtype=dtype), torch.randn(n, n, device=dev, dtype=dtype)
        t = time_call(lambda: a @ b, dev, repeats, 1).to_dict()
        gf = 2 * n ** 3 / t["median_s"] / 1e9
        rows[str(n)] = {"gflops": gf, **t}
        best = max(best, gf)
    return {"peak_gflops": best, "dtype": str(dtype).replace("torch.", ""), "sizes": rows}


def profile_table(module, x, rows: int = 15) -> str:
    """The profiler's operator table (self CPU time) of one forward pass."""
    with torch.inference_mode():
        module(x)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            module(x)
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def run(quick: bool = False, threads: int = 2, img_size: int | None = None, fused: bool = True,
        profile: bool = False) -> dict:
    cfg = dict(QUICK if quick else FULL)
    s = img_size or cfg["img_size"]
    set_threads(threads)
    dev = torch.device("cpu")
    t0 = time.perf_counter()
    torch.manual_seed(0)
    # EdgeSAM built without an image_encoder argument holds a RepViTImageEncoder (typed nn.Module there)
    enc = EdgeSAM(img_size=s, upsample_mode="bilinear").eval().image_encoder
    if fused:
        enc.fuse()
    x = torch.randn(1, 3, s, s)
    flops = count_flops(enc, x)
    # Module.to's stubs omit the memory_format keyword that it accepts at run time
    enc_cl = to_channels_last(copy.deepcopy(enc))
    x_cl = x.contiguous(memory_format=torch.channels_last)
    bf16_ok, bf16_why = bf16_support(dev)

    def bf16_call():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return enc_cl(x_cl)

    with torch.inference_mode():
        t = time_call(lambda: enc(x), dev, cfg["repeats"], cfg["warmup"]).to_dict()
        t_cl = time_call(lambda: enc_cl(x_cl), dev, cfg["repeats"], cfg["warmup"]).to_dict()
        t_bf = time_call(bf16_call, dev, cfg["repeats"], cfg["warmup"]).to_dict() if bf16_ok else None
        err = None
        if bf16_ok:
            ref = enc_cl(x_cl)
            err = float((bf16_call().float() - ref).norm() / ref.norm())
    peak = matmul_peak(cfg["matmul_n"], cfg["repeats"], dev)
    peak_bf = matmul_peak(cfg["matmul_n"], cfg["repeats"], dev, torch.bfloat16) if bf16_ok else None
    gf = lambda tt: flops / tt["median_s"] / 1e9  # noqa: E731
    rep = {"benchmark": "efficiency", "quick": bool(quick), "img_size": s, "fused": fused, "threads": threads,
           "encoder_gflop": flops / 1e9,
           "encoder": t, "encoder_gflops": gf(t),
           "encoder_channels_last": t_cl, "encoder_channels_last_gflops": gf(t_cl),
           "encoder_bf16": t_bf, "encoder_bf16_gflops": gf(t_bf) if t_bf else None,
           "bf16_skipped": None if bf16_ok else bf16_why,
           "bf16_relative_error": err,
           "channels_last_speedup": t["median_s"] / t_cl["median_s"],
           "bf16_speedup_over_fp32": t_cl["median_s"] / t_bf["median_s"] if t_bf else None,
           "matmul": peak, "matmul_bf16": peak_bf,
           "fraction_of_peak": gf(t_cl) / peak["peak_gflops"],
           "fraction_of_peak_contiguous": gf(t) / peak["peak_gflops"],
           "fraction_of_bf16_peak": gf(t_bf) / peak_bf["peak_gflops"] if t_bf and peak_bf else None,
           "profile_table": profile_table(enc_cl, x_cl) if profile else None,
           "machine": describe_machine(dev), "wall_s": None}
    rep["wall_s"] = time.perf_counter() - t0
    return rep


def tables(rep: dict) -> list[Table]:
    rows: list[list[Any]] = [["fp32, NCHW", rep["encoder"], rep["encoder_gflops"], rep.get("fraction_of_peak_contiguous"),
             rep["matmul"]["peak_gflops"]]]
    if "encoder_channels_last" in rep:
        rows.append(["fp32, channels-last (the pipeline)", rep["encoder_channels_last"],
                     rep["encoder_channels_last_gflops"], rep["fraction_of_peak"], rep["matmul"]["peak_gflops"]])
    if rep.get("encoder_bf16"):
        rows.append(["bf16 autocast, channels-last (precision='bf16')", rep["encoder_bf16"], rep["encoder_bf16_gflops"],
                     rep["fraction_of_bf16_peak"], rep["matmul_bf16"]["peak_gflops"]])
    notes = []
    if rep.get("bf16_speedup_over_fp32"):
        notes.append(f"bf16 over fp32 (both channels-last): {rep['bf16_speedup_over_fp32']:.2f}x, relative error of "
                     f"the embedding {rep['bf16_relative_error']:.4f}")
    elif rep.get("bf16_skipped"):
        notes.append(f"bf16 not measured: {rep['bf16_skipped']}")
    out = [Table(f"EdgeSAM encoder at {rep['img_size']} px ({'fused' if rep['fused'] else 'unfused'}), "
                 f"{rep['encoder_gflop']:.1f} GFLOP a pass, {rep['threads']} threads",
                 ["layout and precision", "time", "GFLOP/s", "fraction of the matmul peak"],
                 [[name, f"{t['median_s'] * 1e3:.0f} ms", f"{g:.1f}", f"{frac:.2f} of {pk:.0f}" if frac is not None else "-"]
                  for name, t, g, frac, pk in rows], bold=3, notes=notes)]
    if rep.get("profile_table"):
        out.append(Table("profile of the fp32 channels-last pass (self CPU time)", [], notes=[rep["profile_table"]]))
    return out


def table(rep: dict) -> str:
    return text(tables(rep))


def plot(rep: dict, path: str) -> str:
    bars = {"fp32 NCHW": rep["encoder_gflops"], "fp32 channels-last": rep["encoder_channels_last_gflops"],
            "fp32 matmul peak": rep["matmul"]["peak_gflops"]}
    if rep["encoder_bf16"]:
        bars.update({"bf16 channels-last": rep["encoder_bf16_gflops"],
                     "bf16 matmul peak": rep["matmul_bf16"]["peak_gflops"]})
    return bar_chart_png(path, f"encoder at {rep['img_size']} px: GFLOP/s", {"GFLOP/s": bars}, "GFLOP/s")


def run_from_args(args) -> int:
    check_json_path(args.json)
    rep = run(args.quick, args.threads, args.img_size, not args.unfused, profile=args.profile)
    return finish(args, rep, table, plot)



__all__ = ["run", "table", "tables", "plot", "count_flops", "matmul_peak", "profile_table", "run_from_args"]
