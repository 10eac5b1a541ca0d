"""Pieces of the kernel-head trainer: crop building on real images, the kernel sweep, Huber targets."""

from __future__ import annotations

import torch

from crackess.data.datasets import open_dataset
from crackess.refine import CrackMaskRefiner
from crackess.segment import EdgeSAM
from crackess.train.kernel_head import build_crops, huber_targets, sweep_kernels


def test_crops_and_sweep_on_real_images(data_dir, one_thread):
    torch.manual_seed(0)
    model = EdgeSAM(img_size=128).eval()
    crops = build_crops(model, open_dataset("uav_crack_kaggle:val", data_root=data_dir), max_images=2,
                        max_boxes=2, progress=False)
    n = len(crops)
    assert n >= 2
    assert crops.emb.shape == (n, 256, 8, 8) and crops.m.shape == (n, 1, 32, 32) == crops.gt.shape
    assert crops.gt.sum() > 0  # the ground truth really lands in the crops
    ious = sweep_kernels(CrackMaskRefiner(model, points=4, work_size=64), crops.take(slice(0, 2)), batch=2)
    assert ious.shape == (2, 15) and ((ious >= 0) & (ious <= 1)).all()


def test_huber_targets_take_the_smallest_best_kernel():
    ious = torch.tensor([[0.1, 0.5, 0.5, 0.2] + [0.0] * 11, [0.3] * 15])
    g, informative = huber_targets(ious)
    assert g.tolist() == [1, 0] and informative.tolist() == [True, False]
