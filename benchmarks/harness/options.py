"""Command-line options and default settings of the benchmarks.

Kept free of torch, OpenCV and kornia imports: the CLI builds every parser at
start-up, and only the command that runs should pay for those imports.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

CMRM_FULL = {"batch": 16, "repeats": 7, "warmup": 2, "step_repeats": 5}
CMRM_QUICK = {"batch": 8, "repeats": 3, "warmup": 1, "step_repeats": 2}

ENGINES = ("kornia-unfold", "kornia-convolution", "kornia-shift", "conv2d-count", "crackess")
MORPHOLOGY_FULL: dict[str, Any] = {"batches": (4, 16), "size": 256, "kernels": (3, 15, 31), "repeats": 5, "warmup": 1}
MORPHOLOGY_QUICK: dict[str, Any] = {"batches": (2,), "size": 64, "kernels": (3, 15), "repeats": 3, "warmup": 1}


def add_cmrm_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by ``crackess bench cmrm`` and ``benchmarks/run.py cmrm``."""
    p.add_argument("--quick", action="store_true",
                   help=f"fewer repeats and batch {CMRM_QUICK['batch']} (recorded in the JSON); "
                        "under a minute on 2 cores")
    p.add_argument("--json", metavar="FILE", help="write the full report here")
    p.add_argument("--batch", type=int,
                   help=f"crops per batch (default {CMRM_FULL['batch']}, quick {CMRM_QUICK['batch']})")
    p.add_argument("--size", type=int, default=256, help="crop side in pixels (default 256)")
    p.add_argument("--device", default="cpu", help="cpu or cuda (the reference always runs on the CPU)")
    p.add_argument("--data-root", help="folder of <set>/masks/*.png (default: crackess.data default roots)")
    p.add_argument("--threads", type=int, default=1, help="torch and OpenCV threads (default 1)")
    p.add_argument("--repeats", type=int, help="timed calls per measurement")
    p.add_argument("--warmup", type=int, help="untimed calls before each measurement")
    p.add_argument("--seed", type=int, default=0)


def add_morphology_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by ``crackess bench morphology`` and ``benchmarks/run.py morphology``."""
    p.add_argument("--quick", action="store_true",
                   help=f"batch {MORPHOLOGY_QUICK['batches']}, {MORPHOLOGY_QUICK['size']} px, "
                        f"kernels {MORPHOLOGY_QUICK['kernels']}, fewer repeats")
    p.add_argument("--json", metavar="FILE", help="write the full report here")
    p.add_argument("--batches", type=int, nargs="+",
                   help=f"batch sizes (default {' '.join(map(str, MORPHOLOGY_FULL['batches']))})")
    p.add_argument("--size", type=int, help=f"mask side (default {MORPHOLOGY_FULL['size']})")
    p.add_argument("--kernels", type=int, nargs="+",
                   help=f"odd kernel sizes (default {' '.join(map(str, MORPHOLOGY_FULL['kernels']))})")
    p.add_argument("--engines", nargs="+", metavar="ENGINE", help=f"subset of: {' '.join(ENGINES)}")
    p.add_argument("--repeats", type=int)
    p.add_argument("--warmup", type=int)
    p.add_argument("--no-memory", action="store_true", help="skip the per-cell memory probes (subprocesses)")
    p.add_argument("--no-onnx", action="store_true", help="skip the ONNX exports")
    p.add_argument("--max-gib", type=float, default=3.0,
                   help="skip cells whose predicted working set is larger (default 3 GiB)")
    p.add_argument("--device", default="cpu", help="cpu or cuda (memory probes always run on the CPU)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data-root", help="folder of <set>/masks/*.png (default: crackess.data default roots)")


def _existing_dir(value: str) -> str:
    if not Path(value).is_dir():
        raise argparse.ArgumentTypeError(f"{value!r} is not a folder")
    return value


def _system_common(p: argparse.ArgumentParser, data: bool = True) -> None:
    p.add_argument("--quick", action="store_true", help="a small, fast configuration (recorded in the JSON)")
    p.add_argument("--json", metavar="FILE", help="write the full report here (and a PNG plot beside it)")
    p.add_argument("--plot", metavar="PNG", help="where to write the plot (default: beside --json)")
    p.add_argument("--threads", type=int, default=2, help="torch and OpenCV threads (default 2)")
    p.add_argument("--random-weights", action="store_true",
                   help="small random models instead of the shipped weights (cost only, not quality)")
    if data:
        p.add_argument("--data-root", help="folder of crack sets (default: crackess.data default roots)")


def add_variants_arguments(p: argparse.ArgumentParser) -> None:
    """``crackess bench variants`` / ``benchmarks/run.py variants``."""
    _system_common(p)
    p.add_argument("--data", default="uav_crack_kaggle:val", help="dataset split (default uav_crack_kaggle:val)")
    p.add_argument("--points", type=int, nargs="+", choices=[0, 2, 4, 6], help="variants (default 0 2 4 6)")
    p.add_argument("--prompts", nargs="+", choices=["gt", "detector"], default=["gt", "detector"])
    p.add_argument("--max-images", type=int, help="first N images of the split (default all; quick 3)")
    p.add_argument("--fallback", choices=["initial", "recrop"],
                   help="what a crop without CMRM points keeps: M (the paper) or M' (default: the pipeline's, "
                        "M' with native-scale tiles, M in the paper's layout)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--layout", nargs="+", choices=["native", "paper"], default=["native"],
                   help="native: native-scale segmenter tiles and sliced detection (the default pipeline); "
                        "paper: the whole image and each enlarged box resized to the segmenter input, the "
                        "detector on the whole frame. Several run side by side (default native)")
    p.add_argument("--mask-threshold", type=float, nargs="+", metavar="T",
                   help="mask thresholds (logits) to compare side by side (default: the weights' own)")
    p.add_argument("--weights", metavar="DIR", type=_existing_dir,
                   help="a packed weights folder (crackess weights pack) instead of the shipped one")
    p.add_argument("--precision", nargs="+", choices=["fp32", "bf16"], default=["fp32"],
                   help="segmenter precisions to compare side by side (bf16 needs native bf16 hardware)")
    p.add_argument("--conf", type=float, nargs="+", metavar="C",
                   help="detector confidence thresholds to compare side by side (default: the weights' own)")
    p.add_argument("--neg-clearance", type=int, nargs="+", metavar="R",
                   help="CMRM negative-point clearances from M' to compare side by side (0: every point)")
    p.add_argument("--fuse-boxes", type=float, nargs="+", metavar="F",
                   help="box fusion thresholds to compare side by side (0: off; default: the pipeline's)")
    p.add_argument("--det-tile", type=int, nargs="+", metavar="PX",
                   help="sliced-detector tile sizes (original pixels) to compare side by side, for box recall "
                        "against slice size (default: the weights' own; 0: the whole frame)")
    p.add_argument("--min-mask-score", type=float, nargs="+", metavar="CUT",
                   help="mask-score cuts to run side by side (default: the weights' own; 0 keeps every box)")
    p.add_argument("--det-overlap", type=float, nargs="+", metavar="SHARE",
                   help="sliced-detector tile overlaps (shares of a tile, 0 to 0.75) to compare side by side, "
                        "for box recall against overlap (default 0.2)")


def add_oracle_arguments(p: argparse.ArgumentParser) -> None:
    """``crackess bench oracle``."""
    _system_common(p)
    p.add_argument("--data", default="crack500_448:val", help="dataset split (default crack500_448:val)")
    p.add_argument("--max-images", type=int, help="first N images of the split (default all; quick 4)")
    p.add_argument("--points", type=int, default=4, choices=[2, 4, 6], help="oracle points per window (default 4)")


def add_speed_arguments(p: argparse.ArgumentParser) -> None:
    """``crackess bench speed`` / ``benchmarks/run.py speed``."""
    _system_common(p)
    p.add_argument("--data", default="uav_crack_kaggle:val")
    p.add_argument("--no-sam-package", action="store_true",
                   help="time crackess' own ViT-B even if the segment-anything package is installed")
    p.add_argument("--keep-graph", metavar="FILE", help="keep the exported graph here")
    p.add_argument("--skip", nargs="+", choices=["cmrm", "ort", "reference", "sam", "boxes", "survey", "memory",
                                                "allocator", "ort_session", "graph_chunks", "graph_exporters",
                                                "graph_parts"])
    p.add_argument("--device", default="cpu",
                   help="cpu, cuda or cuda:N: where the eager pipelines, the peers and the segmenters run; on a GPU "
                        "the CPU-memory rows are left out (default cpu)")
    p.add_argument("--ort-provider", choices=["cpu", "cuda"],
                   help="ONNX Runtime provider of the graph rows (default: the device's type; cuda needs "
                        "onnxruntime-gpu)")


def add_efficiency_arguments(p: argparse.ArgumentParser) -> None:
    """``crackess bench efficiency`` / ``benchmarks/run.py efficiency``."""
    _system_common(p, data=False)
    p.add_argument("--img-size", type=int, help="encoder input side (default 1024, quick 256)")
    p.add_argument("--unfused", action="store_true", help="time the encoder without conv+BN folding")
    p.add_argument("--profile", action="store_true", help="add the profiler's operator table of one pass")


def add_memory_arguments(p: argparse.ArgumentParser) -> None:
    """``crackess bench memory`` / ``benchmarks/run.py memory``."""
    _system_common(p, data=False)
