"""Segmentation evaluation (``crackess eval``): precision, recall, IoU, Dice and FPS.

The paper's protocol: prompts are the bounding rectangles of the ground
truth (so the score measures segmentation, not detection); the prediction of
an image is the union of its per-box masks, binarised at logit 0
(probability 0.5). Scores are reported both per image (mean over images)
and pooled (from the summed pixel counts of the whole split).
"""

from __future__ import annotations

import platform
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, cast

import numpy as np
import torch
from tqdm import tqdm

from ..data.boxes import gt_box_prompts
from ..detect import YOLOv8Postprocess
from ..detect.predict import detect_image
from ..errors import InputError
from ..metrics.segmentation import SegMetrics, SegReport
from ..segment.edge_sam import EdgeSAM
from ..segment.predictor import SamPredictor


@dataclass
class EvalReport:
    """Scores of one evaluation run, with what is needed to read the FPS."""

    metrics: SegReport
    fps: float
    seconds_per_image: float
    n_images: int
    n_without_prompts: int
    prompts: str
    img_size: int
    device: str
    cpu: str
    threads: int

    def flat(self) -> dict[str, float]:
        m = self.metrics
        out = {}
        for kind in ("per_image", "pooled"):
            for k, v in asdict(getattr(m, kind)).items():
                out[f"{k}_{kind}"] = v
        out["fps"] = self.fps
        return out

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["metrics"] = self.metrics.to_dict()
        return d

    def table(self) -> str:
        m = self.metrics
        rows = [("per-image mean", m.per_image), ("pooled", m.pooled)]
        lines = [f"{'':16} {'precision':>9} {'recall':>7} {'IoU':>7} {'Dice':>7}"]
        for name, s in rows:
            lines.append(f"{name:16} {s.precision:9.4f} {s.recall:7.4f} {s.iou:7.4f} {s.dice:7.4f}")
        lines.append(f"{self.n_images} images ({self.n_without_prompts} without prompts), prompts={self.prompts}, "
                     f"input {self.img_size}px, {self.fps:.2f} FPS on {self.device} ({self.threads} threads)")
        return "\n".join(lines)


PromptFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def gt_prompts(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return gt_box_prompts(mask)


def detector_prompts(detector, conf: float = 0.25, iou: float = 0.7, max_boxes: int = 32) -> PromptFn:
    """Prompts from a YOLOv8 detector: its boxes in image pixels (the self-prompting protocol)."""
    post = YOLOv8Postprocess(conf=conf, iou=iou, max_det=max_boxes)

    def fn(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
        det = detect_image(detector, image, post)
        n = int(det.num[0])
        return det.boxes[0, :n].double().numpy()

    return fn


@torch.no_grad()
def evaluate_segmenter(model: EdgeSAM, dataset, *, prompt_fn: PromptFn | None = None, prompts: str = "gt",
                       max_images: int | None = None, progress: bool = True) -> EvalReport:
    """Evaluate ``model`` on every sample of ``dataset`` (items are :class:`~crackess.data.Sample`).

    ``prompt_fn(image, mask) -> (K, 4)`` boxes in image pixels; the default
    gives ground-truth boxes. An image without boxes predicts an empty mask.
    """
    if not isinstance(model, EdgeSAM):
        raise InputError(f"evaluate_segmenter needs an EdgeSAM model, got {type(model).__name__}")
    prompt_fn = prompt_fn or gt_prompts
    was_training = model.training
    model.eval()
    pred = SamPredictor(model)
    metrics = SegMetrics()
    n = len(dataset) if max_images is None else min(len(dataset), max_images)
    elapsed, no_prompt = 0.0, 0
    for i in tqdm(range(n), desc="eval", disable=not progress, dynamic_ncols=True):
        sample = dataset[i]
        boxes = np.asarray(prompt_fn(sample.image, sample.mask), dtype=np.float64).reshape(-1, 4)
        t0 = time.perf_counter()
        if len(boxes) == 0:
            no_prompt += 1
            out = np.zeros(sample.mask.shape, bool)
        else:
            pred.set_image(sample.image)
            masks, _, _ = pred.predict_batch(boxes=boxes, multimask_output=False)
            out = cast(np.ndarray, masks[:, 0].any(axis=0))
        elapsed += time.perf_counter() - t0
        metrics.update(out, sample.mask)
    model.train(was_training)
    timed = max(n - no_prompt, 1)
    spi = elapsed / timed
    return EvalReport(
        metrics=metrics.compute(), fps=1.0 / spi if spi > 0 else float("inf"), seconds_per_image=spi, n_images=n,
        n_without_prompts=no_prompt, prompts=prompts, img_size=model.img_size, device=str(model.device),
        cpu=platform.processor() or platform.machine(), threads=torch.get_num_threads(),
    )


__all__ = ["EvalReport", "evaluate_segmenter", "gt_prompts", "detector_prompts"]
