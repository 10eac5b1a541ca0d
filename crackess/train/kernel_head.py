"""Train CMRM's kernel head (``crackess train kernel-head``), both ways, and compare.

1. Crops: for every ground-truth box of a training image, the 20 %-enlarged
   ROI is cut out and re-segmented. ``M`` is the full-image mask sampled
   into the crop, ``M'`` the crop's own mask, and the ground truth is
   sampled likewise. The segmenter is frozen; embeddings are cached.
2. **Huber (paper)**: for each crop, every kernel size is tried
   (re-segmentation with its points), the target is
   ``G = K[argmax IoU]`` and the head's softmax-expected kernel index
   is fitted with a Huber loss (``delta = 0.3``, in kernel-index units).
3. **Soft (ours)**: the DiceFocal loss of the refined mask trains the head
   end to end. ``relaxation="mixture"`` (default) refines each crop with
   every kernel and mixes the refined probabilities with the head's
   softmax; ``"centroid"`` weights the eroded maps and reads soft point
   coordinates, a weaker signal (see ``docs/cmrm.md``).

Both heads, a fixed kernel and the per-crop oracle are then scored on the
validation crops (Dice of the refined crop masks).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
from tqdm import tqdm

from .._files import to_json
from ..checkpoints import atomic_write_bytes
from ..data.boxes import gt_box_prompts
from ..data.datasets import open_dataset
from ..errors import DataError, InputError
from ..metrics.segmentation import SegMetrics
from ..refine.crops import boxes_to_crop_frame, crop_images, crop_valid_mask, enlarge_boxes, sample_into_crops
from ..refine.erosion import KERNEL_SIZES
from ..refine.kernel_head import KernelHead
from ..refine.prompts import check_cmrm_points
from ..refine.refiner import DEFAULT_KERNEL, CrackMaskRefiner
from ..segment.edge_sam import EdgeSAM
from ..segment.transforms import model_input_hw, resize_longest_side
from .common import prepare_run_dir, seed_everything
from .losses import DiceFocalLoss


@dataclass
class CropSet:
    """Cached crops. ``emb (N, 256, g, g)``, ``boxes (N, 4)`` crop model frame,
    ``m, m2 (N, 1, L, L)`` logits, ``gt (N, 1, L, L)`` 0/1, ``valid (N, 1, L, L)`` ROI area."""

    emb: torch.Tensor
    boxes: torch.Tensor
    m: torch.Tensor
    m2: torch.Tensor
    gt: torch.Tensor
    valid: torch.Tensor

    def __len__(self) -> int:
        return self.emb.shape[0]

    def take(self, idx) -> "CropSet":
        return CropSet(*(getattr(self, f)[idx] for f in ("emb", "boxes", "m", "m2", "gt", "valid")))


@torch.no_grad()
def build_crops(model: EdgeSAM, dataset, max_images: int | None = None, max_boxes: int = 8,
                progress: bool = True) -> CropSet:
    """Run the segmenter on whole images and on their enlarged GT-box crops (one encoder call per image)."""
    s, low = model.img_size, model.img_size // 4
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in ("emb", "boxes", "m", "m2", "gt", "valid")}
    n = len(dataset) if max_images is None else min(len(dataset), max_images)
    for i in tqdm(range(n), desc="crops", disable=not progress, dynamic_ncols=True):
        sample = dataset[i]
        boxes_np = gt_box_prompts(sample.mask)[:max_boxes]
        if len(boxes_np) == 0:
            continue
        h, w = sample.mask.shape
        nh, nw = model_input_hw(h, w, s)
        full = torch.from_numpy(np.array(resize_longest_side(sample.image, s))).permute(2, 0, 1)[None].float()
        emb_full = model.image_encoder(model.preprocess(full))
        boxes = torch.from_numpy(boxes_np).float()
        scale_full = nw / w
        low_full, _ = model.decode(emb_full, boxes=boxes * scale_full, multimask_output=False)
        rois = enlarge_boxes(boxes, (h, w))
        img_t = torch.from_numpy(np.array(sample.image, copy=True)).permute(2, 0, 1)[None].float()
        crops = crop_images(img_t, rois, s)
        valid_full = crop_valid_mask(rois, s)
        x = (crops - model.pixel_mean) / model.pixel_std * valid_full
        emb = model.image_encoder(x)
        cboxes = boxes_to_crop_frame(boxes, rois, s)
        m2, _ = model.decode(emb, boxes=cboxes, multimask_output=False)
        m = sample_into_crops(low_full, rois, s, low, src_scale=scale_full * low / s, fill=-20.0)
        gt_full = torch.from_numpy(sample.mask.astype(np.float32))[None, None]
        gt = (sample_into_crops(gt_full, rois, s, low, src_scale=1.0) > 0.5).float()
        for k, v in (("emb", emb.half()), ("boxes", cboxes), ("m", m), ("m2", m2), ("gt", gt),
                     ("valid", crop_valid_mask(rois, s, low))):
            parts[k].append(v)
    if not parts["emb"]:
        raise DataError("no crops: the dataset has no ground-truth boxes")
    return CropSet(*(torch.cat(parts[k]) for k in ("emb", "boxes", "m", "m2", "gt", "valid")))


def _iou(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    p, g = (pred > 0).float().flatten(1), gt.flatten(1)
    inter = (p * g).sum(1)
    union = ((p + g) > 0).float().sum(1)
    return torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(union))


@torch.no_grad()
def sweep_kernels(refiner: CrackMaskRefiner, crops: CropSet, batch: int = 16, progress: bool = False) -> torch.Tensor:
    """IoU against the ground truth of the refined mask for every kernel: ``(N, 15)``."""
    out = []
    for start in tqdm(range(0, len(crops), batch), desc="sweep", disable=not progress, dynamic_ncols=True):
        c = crops.take(slice(start, start + batch))
        rows = []
        for k in range(len(KERNEL_SIZES)):
            idx = torch.full((len(c),), k, dtype=torch.long)
            r = refiner(c.emb.float(), c.boxes, c.m, c.m2, kernel_index=idx)
            rows.append(_iou(r.low_res, c.gt))
        out.append(torch.stack(rows, 1))
    return torch.cat(out)


def huber_targets(ious: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``G`` index per crop (first arg-max, i.e. the smallest best kernel) and whether the kernel matters."""
    best = ious.argmax(1)
    informative = (ious.amax(1) - ious.amin(1)) > 1e-6
    return best, informative


@dataclass
class KernelHeadConfig:
    segmenter: str | None
    data: Sequence[str]
    val: Sequence[str]
    out: str
    mode: str = "both"
    points: int = 4
    epochs: int = 20
    lr: float = 1e-3
    batch: int = 16
    img_size: int | None = None
    max_images: int | None = None
    max_val_images: int | None = None
    fixed_kernel: int = DEFAULT_KERNEL
    temperature: float = 1.0
    relaxation: str = "mixture"
    work_size: int = 256
    seed: int = 0
    progress: bool = True
    data_root: str | None = None
    extra: dict = field(default_factory=dict)


def _train_head(mode: str, refiner: CrackMaskRefiner, crops: CropSet, targets, cfg: KernelHeadConfig, log) -> KernelHead:
    head = KernelHead()
    opt = torch.optim.Adam(head.parameters(), lr=cfg.lr)
    huber = torch.nn.HuberLoss(delta=0.3)
    dfl = DiceFocalLoss()
    g_idx, informative = targets
    pool = torch.arange(len(crops)) if mode == "soft" else torch.nonzero(informative)[:, 0]
    if len(pool) == 0:
        raise DataError("no training crop where the kernel size changes the result")
    gen = torch.Generator().manual_seed(cfg.seed)
    r = CrackMaskRefiner(refiner.segmenter, points=cfg.points, kernel_head=head, soft=cfg.relaxation,
                         work_size=cfg.work_size,
                         temperature=cfg.temperature)
    for epoch in range(cfg.epochs):
        head.train()
        perm = pool[torch.randperm(len(pool), generator=gen)]
        tot, steps = 0.0, 0
        for start in range(0, len(perm), cfg.batch):
            idx = perm[start:start + cfg.batch]
            c = crops.take(idx)
            if mode == "huber":
                logits = head(KernelHead.maps(c.m > 0, c.m2 > 0))
                loss = huber(head.expected_index(logits), g_idx[idx].float())
            else:
                out = r(c.emb.float(), c.boxes, c.m, c.m2)
                loss = dfl(out.low_res * c.valid + (c.valid - 1) * 20, c.gt)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot += loss.item()
            steps += 1
        log(f"  {mode} epoch {epoch + 1}/{cfg.epochs}: loss {tot / max(steps, 1):.4f}")
    return head.eval()


@torch.no_grad()
def _score(low: torch.Tensor, crops: CropSet) -> dict[str, float]:
    metrics = SegMetrics()
    metrics.update((low > 0).float()[:, 0].numpy(), crops.gt[:, 0].numpy() > 0.5)
    rep = metrics.compute()
    return {"dice_per_crop": rep.per_image.dice, "dice_pooled": rep.pooled.dice, "iou_pooled": rep.pooled.iou}


@torch.no_grad()
def _refine_all(refiner: CrackMaskRefiner, crops: CropSet, batch: int, kernel_index=None) -> torch.Tensor:
    outs = []
    for start in range(0, len(crops), batch):
        c = crops.take(slice(start, start + batch))
        ki = None if kernel_index is None else kernel_index[start:start + batch]
        outs.append(refiner(c.emb.float(), c.boxes, c.m, c.m2, kernel_index=ki).low_res)
    return torch.cat(outs)


def train_kernel_head(cfg: KernelHeadConfig) -> dict[str, Any]:
    """Build crops, train the requested head(s), write heads and ``comparison.json``."""
    if cfg.mode not in ("huber", "soft", "both"):
        raise InputError(f"mode must be huber, soft or both, got {cfg.mode!r}")
    check_cmrm_points(cfg.points)
    log = print
    out = prepare_run_dir(cfg.out, log)
    seed_everything(cfg.seed)
    if cfg.segmenter:
        model = EdgeSAM.from_checkpoint(cfg.segmenter, img_size=cfg.img_size)
    else:
        log("warning: no --segmenter; using random weights (only a smoke test)")
        model = EdgeSAM(img_size=cfg.img_size or 256)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    t0 = time.perf_counter()
    train = build_crops(model, open_dataset(list(cfg.data), data_root=cfg.data_root), cfg.max_images,
                        progress=cfg.progress)
    val = build_crops(model, open_dataset(list(cfg.val), data_root=cfg.data_root), cfg.max_val_images,
                      progress=cfg.progress)
    log(f"{len(train)} training crops, {len(val)} validation crops ({time.perf_counter() - t0:.0f} s)")
    base = CrackMaskRefiner(model, points=cfg.points, fixed_kernel=cfg.fixed_kernel, work_size=cfg.work_size)
    t1 = time.perf_counter()
    train_ious = sweep_kernels(base, train, cfg.batch, cfg.progress)
    val_ious = sweep_kernels(base, val, cfg.batch, cfg.progress)
    targets = huber_targets(train_ious)
    log(f"kernel sweep: {time.perf_counter() - t1:.0f} s; kernel matters on {int(targets[1].sum())}/{len(train)} "
        f"training crops; target histogram {torch.bincount(targets[0][targets[1]], minlength=15).tolist()}")
    results: dict[str, Any] = {
        "no_refinement_M": _score(val.m, val),
        "recrop_Mprime": _score(val.m2, val),
        f"fixed_kernel_{cfg.fixed_kernel}": _score(_refine_all(base, val, cfg.batch), val),
        "oracle_kernel": _score(_refine_all(base, val, cfg.batch, val_ious.argmax(1)), val),
    }
    modes = ("huber", "soft") if cfg.mode == "both" else (cfg.mode,)
    for mode in modes:
        head = _train_head(mode, base, train, targets, cfg, log)
        head.save(out / f"kernel_head_{mode}.pt", meta={"mode": mode, "points": cfg.points, "data": list(cfg.data)})
        r = CrackMaskRefiner(model, points=cfg.points, kernel_head=head, work_size=cfg.work_size)
        results[f"head_{mode}"] = _score(_refine_all(r, val, cfg.batch), val)
    summary = {"points": cfg.points, "train_crops": len(train), "val_crops": len(val), "results": results,
               "seconds": time.perf_counter() - t0}
    atomic_write_bytes(out / "comparison.json", to_json(summary, indent=1, nonfinite="null").encode())
    log(format_table(results))
    return summary


def format_table(results: dict[str, dict[str, float]]) -> str:
    lines = [f"{'variant':24} {'Dice/crop':>9} {'Dice pooled':>11} {'IoU pooled':>10}"]
    for k, v in results.items():
        lines.append(f"{k:24} {v['dice_per_crop']:9.4f} {v['dice_pooled']:11.4f} {v['iou_pooled']:10.4f}")
    return "\n".join(lines)


__all__ = ["CropSet", "build_crops", "sweep_kernels", "huber_targets", "KernelHeadConfig", "train_kernel_head",
           "format_table"]
