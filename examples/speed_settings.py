"""Time the shipped pipeline in fp32 and bf16, with each CMRM engine, on one image, and compare masks.

    python examples/speed_settings.py [image.jpg]

bf16 needs a CPU with AMX or AVX512-BF16 (or a GPU with bf16); elsewhere it is refused and skipped.
"""

import sys
import time

import crackess
from crackess.data.io import read_image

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
