"""Run the whole chain on an image with your own weights and print the cracks.

    python examples/pipeline.py seg.pt best.pt image.jpg [mm_per_px]
"""

import sys

import crackess
from crackess.data.io import read_image, write_png_atomic

seg, det, path, *rest = sys.argv[1:]
pipe = crackess.Pipeline.from_checkpoints(segmenter=seg, detector=det, points=4)
image = read_image(path)
result = pipe(image, mm_per_px=float(rest[0]) if rest else None)
for c in result.cracks:
    print(f"crack {c.index}: length {c.length_px:.0f} px, max width {c.max_width_px:.1f} px, "
          f"orientation {c.orientation_deg:.0f} deg")
write_png_atomic("overlay.png", result.overlay(image))
print(result.timings)
