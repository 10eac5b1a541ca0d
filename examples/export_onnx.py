"""Export the shipped pipeline as one ONNX graph, run it with ONNX Runtime and compare it with PyTorch.

    python examples/export_onnx.py [image.jpg] [out.onnx]

Two graphs of the same pipeline: the default (``torch.export``, the picked tiles in one batch: the
form TensorRT's op check accepts with CMRM's loops; about a minute) and the picked tiles 16 at a time
in a Loop (``tile_chunk=16``, the TorchScript exporter's, for ONNX Runtime on a CPU: its memory
follows the chunk; a few seconds). docs/export.md compares them.
"""

import os
import sys
import tempfile
import time

import crackess
from crackess.data.io import read_image
from crackess.export import OrtPipeline, check_trt_compatible, export_pipeline

image = read_image(sys.argv[1] if len(sys.argv) > 1 else "examples/uav_crack.jpg")
scratch = None if len(sys.argv) > 2 else tempfile.TemporaryDirectory()   # no file named: none kept
out = sys.argv[2] if scratch is None else os.path.join(scratch.name, "crackess.onnx")
h, w = image.shape[:2]
pipe = crackess.Pipeline.from_pretrained(points=4)
eager = pipe(image)

for chunk in (None, 16):           # None: the default (one batch, torch.export)
    path = out if chunk is None else out.replace(".onnx", ".chunked.onnx")
    report = export_pipeline(pipe, path, h, w, tile_chunk=chunk)
    print(report.summary())
    problems = check_trt_compatible(report.path)
    print(f"  TensorRT op check: {'ok' if not problems else problems[0]}")
    runner = OrtPipeline(report.path, threads=2)
    runner(image)                                          # warm-up: the session's arena grows on its first call
    t = time.perf_counter()
    result = runner(image)
    union = (result.mask | eager.mask).sum()
    iou = 1.0 if union == 0 else (result.mask & eager.mask).sum() / union
    print(f"  ONNX Runtime {time.perf_counter() - t:.2f} s, {len(result.boxes)} boxes, mask IoU with PyTorch {iou:.4f}")
if scratch is not None:
    scratch.cleanup()
