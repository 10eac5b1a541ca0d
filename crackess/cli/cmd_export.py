"""``crackess export onnx``: the whole chain as one ONNX graph; ``crackess export check``: TensorRT op check."""

from __future__ import annotations

from ._pipe import add_pipeline_args, build_pipeline


def register(sub) -> None:
    p = sub.add_parser("export", help="export the pipeline as one ONNX graph (TensorRT-ready)",
                       description="Export detector -> segmenter -> CMRM -> paste-back as a single static ONNX graph.")
    kinds = p.add_subparsers(dest="export_kind", metavar="{onnx,check}")
    kinds.required = True
    o = kinds.add_parser("onnx", help="write the single-graph pipeline",
                         description="Input 'image' float32 (1, 3, H, W) RGB 0..255; outputs mask (> 0.5 is crack), "
                                     "boxes, scores, num_boxes, points, point_labels. See docs/export.md.")
    o.add_argument("--out", required=True, help="output .onnx file")
    o.add_argument("--height", type=int, required=True, help="image height H the graph is built for")
    o.add_argument("--width", type=int, required=True, help="image width W the graph is built for")
    o.add_argument("--fp16", action="store_true", help="store weights as float16 (half the file; math stays fp32)")
    o.add_argument("--opset", type=int, help="ONNX opset (default: 16 for the TorchScript exporter, 18 for dynamo)")
    o.add_argument("--upsample", default="bilinear", choices=["bilinear", "bicubic"],
                   help="encoder fusion upsampling in the graph (TensorRT has no cubic resize)")
    o.add_argument("--no-check", action="store_true", help="skip onnx.checker and the TensorRT op check")
    o.add_argument("--static-tiles", action="store_true",
                   help="a static graph: every tile of the grid segmented, CMRM's connected-component "
                        "rounds unrolled and every erosion kernel row compared, instead of only the tiles that "
                        "hold a box (NonZero, data-dependent batch; TensorRT 8.5+), rounds that stop when stable "
                        "and the rows of the largest kernel in use (two Loops)")
    o.add_argument("--unrolled-cc", action="store_true",
                   help="keep the tile pick but run CMRM's connected components as 24 unrolled rounds and "
                        "compare every erosion kernel row, instead of two Loops (for runtimes whose Loop support "
                        "you have not checked)")
    o.add_argument("--tile-chunk", type=int, default=0, metavar="N",
                   help="segment the picked tiles N at a time in an ONNX Loop (for ONNX Runtime on a CPU: memory "
                        "follows N, not the number of tiles; 16 works well). It needs the TorchScript exporter, "
                        "and the tile loop then holds CMRM's loops, which the TensorRT op check refuses, so the "
                        "default 0 runs the tiles as one batch")
    o.add_argument("--exporter", choices=["dynamo", "torchscript"],
                   help="dynamo: through torch.export, CMRM's loops as torch while_loop operators (the default "
                        "without --tile-chunk); torchscript: torch.onnx.export(dynamo=False), deprecated from torch "
                        "2.16 (the default with --tile-chunk). docs/export.md compares them")
    add_pipeline_args(o)
    o.set_defaults(func=run_onnx)
    c = kinds.add_parser("check", help="list what would stop TensorRT 8.6 / 10.x from building a graph")
    c.add_argument("graph", help=".onnx file")
    c.set_defaults(func=run_check)


def run_onnx(args) -> int:
    # imported when the command runs: `crackess --help` and the other commands start without it
    from ..errors import InputError
    from ..export.pipeline_graph import export_pipeline
    from ..export.trt_ops import check_trt_compatible

    if args.cmrm_engine == "opencv":
        raise InputError("--cmrm-engine opencv cannot be exported: a graph holds the tensor CMRM code "
                         "(leave the flag out, or pass auto or tensor)")
    # a flag the graph would not honour is refused, never accepted and dropped
    if args.mm_per_px is not None:
        raise InputError("--mm-per-px does not apply to an exported graph: it returns pixels; pass the scale to "
                         "the runner instead (OrtPipeline(...)(image, mm_per_px=...))")
    if str(args.device) != "cpu":
        raise InputError(f"--device {args.device} does not apply to an export: the graph is traced on the CPU and "
                         "runs wherever ONNX Runtime or TensorRT runs it")
    if args.precision != "fp32":
        raise InputError("--precision bf16 applies to eager runs; an exported graph is fp32 (use --fp16 for half "
                         "the file, and let TensorRT choose its precision)")
    pipe = build_pipeline(args)
    print(f"exporting {args.height}x{args.width}, points={args.points}, max_boxes={args.max_boxes} "
          "(tracing takes a minute or two) ...", flush=True)
    rep = export_pipeline(pipe, args.out, args.height, args.width, points=args.points, max_boxes=args.max_boxes,
                          fp16=args.fp16, opset=args.opset, upsample=args.upsample, check=not args.no_check,
                          dynamic_tiles=not args.static_tiles, cc_loop=False if args.unrolled_cc else None,
                          tile_chunk=args.tile_chunk, exporter=args.exporter)
    print(rep.summary())
    if not args.no_check and rep.tile_chunk and rep.cc_loop:
        print("onnx.checker (full): ok; TensorRT op check: skipped (the tile loop holds CMRM's loops; "
              "for TensorRT export with --tile-chunk 0 or --unrolled-cc)")
    elif not args.no_check:
        problems = check_trt_compatible(rep.path)
        if problems:
            print(f"TensorRT op check: {len(problems)} problem(s):")
            for line in problems[:50]:
                print("  " + line)
            return 1
        print("onnx.checker (full): ok; TensorRT op check: ok")
    return 0


def run_check(args) -> int:
    # imported when the command runs: `crackess --help` and the other commands start without it
    from pathlib import Path

    from ..errors import InputError
    from ..export.trt_ops import check_trt_compatible

    if not Path(args.graph).is_file():
        raise InputError(f"no such file: {args.graph}")
    problems = check_trt_compatible(args.graph)
    for line in problems:
        print(line)
    print(f"{args.graph}: {'ok' if not problems else f'{len(problems)} problem(s)'}")
    return 1 if problems else 0
