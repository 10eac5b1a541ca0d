"""Time the shipped pipeline in fp32 and bf16, with each CMRM engine, on one image, and compare masks;
then the sliced detector's tile overlap (``det_overlap``) against its tile count and boxes.

    python examples/speed_settings.py [image.jpg]

bf16 needs a CPU with AMX or AVX512-BF16 (or a GPU with bf16); elsewhere it is refused and skipped.
"""

import sys
import time

import numpy as np

import crackess
from crackess.data.io import read_image

# glibc's malloc would hand every frame's activations back to the kernel and fault them in
# again; the crackess command does this itself (docs/pipeline.md, "Speed settings")
crackess.tune_allocator()
image = read_image(sys.argv[1] if len(sys.argv) > 1 else "examples/uav_crack.jpg")
settings = [("fp32", "auto"), ("fp32", "tensor"), ("bf16", "auto")]
masks = {}
for precision, engine in settings:
    try:
        pipe = crackess.Pipeline.from_pretrained(points=4, precision=precision, cmrm_engine=engine)
    except crackess.InputError as e:
        print(f"{precision}/{engine}: skipped ({e})")
        continue
    pipe(image)                                           # warm-up
    t = time.perf_counter()
    result = pipe(image)
    masks[(precision, engine)] = result.mask
    print(f"{precision:4s} engine={engine:6s} ({pipe.active_cmrm_engine}): {time.perf_counter() - t:.2f} s, "
          f"{int(result.mask.sum())} crack pixels")
ref = masks[("fp32", "auto")]
for key, m in masks.items():
    union = (m | ref).sum()
    print(f"{key}: mask IoU with fp32/auto {1.0 if union == 0 else (m & ref).sum() / union:.4f}")

# More overlap: more detector tiles, more cracks found whole in some tile, more time (docs/benchmarks.md).
# The image repeated 3 x 3 stands in for a survey frame, which the detector sees as many tiles.
frame = np.ascontiguousarray(np.tile(image, (3, 3, 1)))
base = crackess.Pipeline.from_pretrained(points=0)
for overlap in (0.1, 0.2, 0.5):
    pipe = base.with_config(det_overlap=overlap)
    pipe(frame)                                           # warm-up
    t = time.perf_counter()
    result = pipe(frame)
    tiles = len(pipe.core.det_tile_grid(frame.shape[:2]))
    print(f"det_overlap={overlap}: {tiles} detector tiles, {len(result.boxes)} boxes, {time.perf_counter() - t:.2f} s")
