"""Draw CMRM's maps and points on real crops with the shipped weights -> docs/img/cmrm_maps.png.

Run from the repository root: ``python docs/img/cmrm_maps.py [--data-root DIR]``. Each row is one crop
(a ground-truth box of a ``uav_crack_kaggle:val`` image, enlarged by 20 %): the crop, the ground truth,
M (the full-image mask mapped into the crop), M' (the crop re-segmented), the eroded difference map
M & ~M' with its negative points (red), the eroded intersection map M & M' with its positive points
(green), and the refined mask.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

import crackess
from crackess.data.boxes import gt_box_prompts
from crackess.data.datasets import open_dataset
from crackess.refine.crops import (boxes_to_crop_frame, crop_images, crop_valid_mask, enlarge_boxes,
                                   sample_into_crops)

TILE = 160


def _tile(a: np.ndarray, color=(255, 255, 255)) -> np.ndarray:
    if a.dtype == bool:
        rgb = np.zeros(a.shape + (3,), np.uint8)
        rgb[a] = color
        a = rgb
    return cv2.resize(a, (TILE, TILE), interpolation=cv2.INTER_NEAREST)


def _dots(tile: np.ndarray, pts, labels, src: int, want: int) -> np.ndarray:
    out = tile.copy()
    for (x, y), lab in zip(pts, labels):
        if lab == want:
            c = (40, 220, 40) if lab == 1 else (230, 40, 40)
            cv2.circle(out, (int((x + 0.5) * TILE / src), int((y + 0.5) * TILE / src)), 5, c, -1)
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data-root")
    ap.add_argument("--rows", type=int, default=4)
    ap.add_argument("--out", default=str(Path(__file__).with_name("cmrm_maps.png")))
    args = ap.parse_args()
    torch.manual_seed(0)
    pipe = crackess.Pipeline.from_pretrained(points=4)
    seg, refiner = pipe.segmenter, pipe.refiner
    s, low = seg.img_size, seg.img_size // 4
    ds = open_dataset("uav_crack_kaggle:val", data_root=args.data_root)
    rows = []
    i = 0
    while len(rows) < args.rows and i < len(ds):
        sample = ds[i]
        i += 1
        boxes = gt_box_prompts(sample.mask)
        if len(boxes) == 0:
            continue
        image = torch.from_numpy(sample.image.astype(np.float32)).permute(2, 0, 1)[None]
        b = torch.from_numpy(boxes[:1]).float()
        with torch.inference_mode():
            segd = pipe.core.segment(image, b)
            rois = enlarge_boxes(b, sample.mask.shape)
            crops = crop_images(image, rois, s)
            x = (crops - seg.pixel_mean) / seg.pixel_std * crop_valid_mask(rois, s)
            emb = seg.image_encoder(x)
            cb = boxes_to_crop_frame(b, rois, s)
            m2, _ = seg.decode(emb, boxes=cb)
            h, w = sample.mask.shape
            nh, nw = segd.input_hw
            m = sample_into_crops(segd.low_full, rois, s, low, src_scale=(nw / w) * low / s, fill=-20.0)
            out = refiner(emb, cb, m, m2)
            gt = sample_into_crops(torch.from_numpy(sample.mask.astype(np.float32))[None, None], rois, s,
                                   refiner.work_size, src_scale=1.0) > 0.5
        size = (refiner.work_size, refiner.work_size)
        up = lambda t: (F.interpolate(t, size, mode="bilinear", align_corners=False) > 0)[0, 0].numpy()  # noqa
        pts = out.prompts.points[0].numpy()
        labs = out.prompts.labels[0].numpy()
        crop_img = crops[0].permute(1, 2, 0).clamp(0, 255).byte().numpy()
        tiles = [_tile(crop_img), _tile(gt[0, 0].numpy()), _tile(up(m), (120, 170, 255)),
                 _tile(up(m2), (255, 200, 90)),
                 _dots(_tile(out.prompts.diff[0].numpy(), (255, 140, 140)), pts, labs, refiner.work_size, 0),
                 _dots(_tile(out.prompts.inter[0].numpy(), (140, 255, 140)), pts, labs, refiner.work_size, 1),
                 _dots(_dots(_tile(up(out.low_res)), pts, labs, refiner.work_size, 0), pts, labs,
                       refiner.work_size, 1)]
        rows.append(np.concatenate([np.pad(t, ((2, 2), (2, 2), (0, 0)), constant_values=60) for t in tiles], 1))
    head = np.full((28, rows[0].shape[1], 3), 255, np.uint8)
    for j, name in enumerate(["crop", "ground truth", "M", "M'", "M&~M' eroded, -", "M&M' eroded, +",
                              "refined"]):
        cv2.putText(head, name, (j * (TILE + 4) + 6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    img = np.concatenate([head] + rows, 0)
    cv2.imwrite(args.out, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
