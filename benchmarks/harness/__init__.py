"""Benchmarks behind ``crackess bench``, one sub-command each: ``variants`` (0 against
2/4/6-point CMRM, ground-truth and detector boxes, P/R/IoU/Dice), ``speed`` (frame-rate
ratios: CMRM's cost, ONNX Runtime against eager, against UNet-VGG16 and SAM ViT-B),
``efficiency`` (encoder GFLOP/s against the matmul peak), ``memory`` (peak RSS of a
3500 x 2000 frame), ``oracle`` (does the decoder listen to points?), ``cmrm`` (the tensor
CMRM against the paper's reference) and ``morphology`` (binary elliptical erosion engines).

Every benchmark follows one contract (``benchmarks/README.md``): inputs come
from real crack masks with fixed seeds, every timed call is warmed up first,
the device is synchronised before a clock is read, results are reported as
medians with their inter-quartile range, and a JSON report records the
machine, the library versions and the thread settings next to the numbers,
including the cells where our code loses.

The modules import torch and OpenCV (kornia, for the erosion comparison, is
the ``[bench]`` extra); :mod:`benchmarks.harness.options` imports none of them,
so ``crackess --help`` stays fast. ``python benchmarks/run.py NAME`` runs
one from a checkout.
"""
