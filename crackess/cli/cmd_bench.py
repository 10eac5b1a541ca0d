"""``crackess bench <what>``: a thin front for the benchmark harness (method in ``benchmarks/README.md``).

The harness lives in the source checkout, in ``benchmarks/harness/``, not in the installed
library (it holds a ViT-B timing model, git calls and kornia's engines). From a checkout (an
editable install, or a run from its root) this command finds it; elsewhere it says where it is.
Parsers come from ``benchmarks.harness.options``, which imports no torch; a benchmark module
itself is imported only when its command runs.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

from ..errors import InputError

CHECKOUT = Path(__file__).resolve().parents[2]     # the folder holding crackess/ and benchmarks/


def _harness(name: str):
    """``benchmarks.harness.<name>``, from the path or from this checkout; ``None`` without one."""
    try:
        return importlib.import_module(f"benchmarks.harness.{name}")
    except ModuleNotFoundError as exc:
        if not (exc.name or "").startswith("benchmarks"):
            raise
    if (CHECKOUT / "benchmarks" / "harness" / "__init__.py").is_file():
        sys.path.insert(0, str(CHECKOUT))
        return importlib.import_module(f"benchmarks.harness.{name}")
    return None


def _runner(module: str):
    def run(args) -> int:
        mod = _harness(module)
        if mod is None:
            raise InputError("crackess bench runs from a source checkout: its harness is benchmarks/harness/ there, "
                             "not part of the installed package")
        return mod.run_from_args(args)

    return run


def register(sub) -> None:
    options = _harness("options")
    if options is None:
        stub = sub.add_parser("bench", help="benchmarks (from a source checkout: benchmarks/harness/)")
        stub.add_argument("rest", nargs="*")
        stub.set_defaults(func=_runner("options"))
        return
    add_cmrm_arguments, add_efficiency_arguments, add_memory_arguments, add_morphology_arguments, \
        add_oracle_arguments, add_speed_arguments, add_variants_arguments = (
            getattr(options, f"add_{n}_arguments")
            for n in ("cmrm", "efficiency", "memory", "morphology", "oracle", "speed", "variants"))

    p = sub.add_parser("bench", help="benchmarks: variants, speed, efficiency, memory, oracle, CMRM, erosion engines",
                       description="Timed, seeded benchmarks on real crack masks; each prints a table and "
                                   "--json writes the full report with machine metadata.")
    bsub = p.add_subparsers(dest="what", metavar="WHAT")

    c = bsub.add_parser("cmrm", help="tensor CMRM (whole batch) against the NumPy/OpenCV reference (loop)",
                        description="Time the batched tensor CMRM point extraction against the paper's "
                                    "NumPy/OpenCV reference on real crack crops, and check that both give "
                                    "the same points (deterministic mode).")
    add_cmrm_arguments(c)
    c.set_defaults(func=_runner("cmrm"))

    m = bsub.add_parser("morphology", help="binary elliptical erosion: kornia engines, conv2d count, ours",
                        description="Speed, peak memory, exactness against cv2.erode and ONNX size of binary "
                                    "elliptical erosion engines on real crack masks.")
    add_morphology_arguments(m)
    m.set_defaults(func=_runner("morphology"))

    for name, add, help_ in (
            ("variants", add_variants_arguments, "0 vs 2/4/6-point CMRM: P/R/IoU/Dice and FPS, GT and detector boxes"),
            ("speed", add_speed_arguments, "throughput ratios: CMRM cost, ORT vs eager, vs reference, vs SAM ViT-B"),
            ("efficiency", add_efficiency_arguments, "encoder GFLOP/s against the fp32 matmul peak"),
            ("memory", add_memory_arguments, "peak RSS for one 3500x2000 image end to end"),
            ("oracle", add_oracle_arguments, "box alone vs box + oracle points from its errors: does the decoder "
                                             "listen to points?")):
        s = bsub.add_parser(name, help=help_, description=help_)
        add(s)
        s.set_defaults(func=_runner(name))

    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
