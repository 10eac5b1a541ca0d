"""Build an INT8 (+FP16) TensorRT engine from a crackess single-graph export, calibrated on real images.

Run on the target device (TensorRT's Python package and pycuda or cuda-python are needed there; neither
is a crackess dependency):

    python benchmarks/trt_int8.py GRAPH.onnx CALIB_DIR --engine GRAPH.int8.engine [--cache GRAPH.calib]
        [--max-images 64] [--workspace-mb 2048]

Images of CALIB_DIR are read with crackess' image reader and resized (OpenCV, area filter) to the graph's
static input size. The calibration cache is written next to the engine and reused by later builds.
Not run in this project's CI: no GPU there. Written against the TensorRT 8.6 / 10.x Python API.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def _images(folder: Path, hw: tuple[int, int], limit: int):
    import cv2

    from crackess.data.io import read_image
    from crackess.errors import CrackessError

    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in {".jpg", ".jpeg", ".png", ".bmp", ".tif",
                                                                     ".tiff"})
    n = 0
    for f in files:
        if n >= limit:
            break
        try:
            img = read_image(f)
        except CrackessError as e:
            print(f"skipping {f.name}: {e}", file=sys.stderr)
            continue
        img = cv2.resize(img, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
        n += 1
        yield np.ascontiguousarray(img.transpose(2, 0, 1)[None], dtype=np.float32)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("graph")
    ap.add_argument("calib_dir")
    ap.add_argument("--engine", required=True)
    ap.add_argument("--cache", help="calibration cache file (default: beside the engine)")
    ap.add_argument("--max-images", type=int, default=64)
    ap.add_argument("--workspace-mb", type=int, default=2048)
    args = ap.parse_args(argv)

    import onnx
    import tensorrt as trt
    try:
        from cuda import cudart  # cuda-python
    except ImportError:
        cudart = None
        import importlib

        importlib.import_module("pycuda.autoinit")  # creates the CUDA context
        import pycuda.driver as cuda

    model = onnx.load(args.graph, load_external_data=False)
    dims = [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim]
    hw = (dims[2], dims[3])
    cache = Path(args.cache or Path(args.engine).with_suffix(".calib"))
    nbytes = int(np.prod(dims)) * 4

    class Calibrator(trt.IInt8EntropyCalibrator2):
        def __init__(self):
            super().__init__()
            self.batches = _images(Path(args.calib_dir), hw, args.max_images)
            if cudart is not None:
                self.buf = cudart.cudaMalloc(nbytes)[1]
            else:
                self.buf = cuda.mem_alloc(nbytes)

        def get_batch_size(self):
            return 1

        def get_batch(self, names):
            try:
                x = next(self.batches)
            except StopIteration:
                return None
            if cudart is not None:
                cudart.cudaMemcpy(self.buf, x.ctypes.data, nbytes, cudart.cudaMemcpyKind.cudaMemcpyHostToDevice)
            else:
                cuda.memcpy_htod(self.buf, x)
            return [int(self.buf)]

        def read_calibration_cache(self):
            return cache.read_bytes() if cache.exists() else None

        def write_calibration_cache(self, data):
            cache.write_bytes(bytes(data))

    logger = trt.Logger(trt.Logger.INFO)
    builder = trt.Builder(logger)
    flags = 1 << int(trt.NetworkDefinitionCreationFlag.EXPLICIT_BATCH) if hasattr(
        trt.NetworkDefinitionCreationFlag, "EXPLICIT_BATCH") else 0
    network = builder.create_network(flags)
    parser = trt.OnnxParser(network, logger)
    if not parser.parse_from_file(args.graph):
        for i in range(parser.num_errors):
            print(parser.get_error(i), file=sys.stderr)
        return 1
    config = builder.create_builder_config()
    config.set_memory_pool_limit(trt.MemoryPoolType.WORKSPACE, args.workspace_mb << 20)
    config.set_flag(trt.BuilderFlag.INT8)
    config.set_flag(trt.BuilderFlag.FP16)
    config.int8_calibrator = Calibrator()
    engine = builder.build_serialized_network(network, config)
    if engine is None:
        print("TensorRT could not build the engine (see the log above)", file=sys.stderr)
        return 1
    Path(args.engine).write_bytes(bytes(engine))
    print(f"engine: {args.engine}; calibration cache: {cache}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
