"""Compare the 0/2/4/6-point CMRM variants on one image, each built from the same PipelineConfig.

    python examples/variants_from_config.py [image.jpg]

One pipeline loads the shipped weights; each variant is ``dataclasses.replace`` of its config, so
every other setting (thresholds, layout, engine) is the same in all four.
"""

import sys
from dataclasses import replace

import crackess
from crackess.data.io import read_image

image = read_image(sys.argv[1] if len(sys.argv) > 1 else "examples/uav_crack.jpg")
base = crackess.Pipeline.from_pretrained(points=4)
print(base.config)
for points in (0, 2, 4, 6):
    pipe = crackess.Pipeline(base.segmenter, base.detector, base.kernel_head, hr_head=base.hr_head,
                             config=replace(base.config, points=points))
    result = pipe(image)
    print(f"{points} points: {len(result.boxes)} boxes, {int(result.mask.sum())} crack pixels, "
          f"{len(result.cracks)} cracks, {sum(result.timings.values()):.2f} s")
