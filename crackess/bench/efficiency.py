"""``crackess bench efficiency``: EdgeSAM encoder GFLOP/s against the machine's measured fp32 matmul peak.

FLOPs are counted with ``torch.utils.flop_counter`` on one forward pass
(multiply and add counted as two). The peak is the best of several large
square fp32 matmuls on the same threads. Their ratio says how much of the
machine the encoder's convolutions use.
"""

from __future__ import annotations

import time

import torch

from .common import check_json_path, describe_machine, set_threads, time_call
from .system import bar_chart_png, finish, script_main

FULL = {"img_size": 1024, "repeats": 5, "warmup": 2, "matmul_n": (1024, 2048, 3072)}
QUICK = {"img_size": 256, "repeats": 2, "warmup": 1, "matmul_n": (512, 1024)}


def count_flops(module, x) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with torch.inference_mode(), FlopCounterMode(display=False) as fc:
        module(x)
    return int(fc.get_total_flops())


def matmul_peak(sizes, repeats: int, dev) -> dict:
    best, rows = 0.0, {}
    for n in sizes:
        a, b = torch.randn(n, n, device=dev), torch.randn(n, n, device=dev)
        t = time_call(lambda: a @ b, dev, repeats, 1).to_dict()
        gf = 2 * n ** 3 / t["median_s"] / 1e9
        rows[str(n)] = {"gflops": gf, **t}
        best = max(best, gf)
    return {"peak_gflops": best, "sizes": rows}


def run(quick: bool = False, threads: int = 2, img_size: int | None = None, fused: bool = True) -> dict:
    from ..segment import EdgeSAM

    cfg = dict(QUICK if quick else FULL)
    s = img_size or cfg["img_size"]
    set_threads(threads)
    dev = torch.device("cpu")
    t0 = time.perf_counter()
    torch.manual_seed(0)
    enc = EdgeSAM(img_size=s, upsample_mode="bilinear").eval().image_encoder
    if fused:
        enc.fuse()
    x = torch.randn(1, 3, s, s)
    flops = count_flops(enc, x)
    with torch.inference_mode():
        t = time_call(lambda: enc(x), dev, cfg["repeats"], cfg["warmup"]).to_dict()
    peak = matmul_peak(cfg["matmul_n"], cfg["repeats"], dev)
    achieved = flops / t["median_s"] / 1e9
    return {"benchmark": "efficiency", "quick": bool(quick), "img_size": s, "fused": fused, "threads": threads,
            "encoder_gflop": flops / 1e9, "encoder": t, "encoder_gflops": achieved, "matmul": peak,
            "fraction_of_peak": achieved / peak["peak_gflops"], "machine": describe_machine(dev),
            "wall_s": time.perf_counter() - t0}


def table(rep: dict) -> str:
    return (f"EdgeSAM encoder at {rep['img_size']} ({'fused' if rep['fused'] else 'unfused'}, {rep['threads']} "
            f"threads): {rep['encoder_gflop']:.1f} GFLOP in {rep['encoder']['median_s'] * 1e3:.0f} ms = "
            f"{rep['encoder_gflops']:.1f} GFLOP/s; fp32 matmul peak {rep['matmul']['peak_gflops']:.1f} GFLOP/s; "
            f"fraction of peak {rep['fraction_of_peak']:.3f}")


def plot(rep: dict, path: str) -> str:
    return bar_chart_png(path, "encoder GFLOP/s vs fp32 matmul peak",
                         {"GFLOP/s": {"encoder": rep["encoder_gflops"], "matmul peak": rep["matmul"]["peak_gflops"]}},
                         "GFLOP/s")


def run_from_args(args) -> int:
    check_json_path(args.json)
    rep = run(args.quick, args.threads, args.img_size, not args.unfused)
    return finish(args, rep, table, plot)


def main(argv=None) -> int:
    return script_main("efficiency", argv)


__all__ = ["run", "table", "plot", "count_flops", "matmul_peak", "run_from_args", "main"]
