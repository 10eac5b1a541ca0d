"""``crackess.Pipeline``: detector -> segmenter -> CMRM -> full-resolution mask and measurements.

The chain for one image (paper Section III-A):

1. letterbox the full image for the detector and keep the top-K boxes
   (or take the caller's ``boxes``: the paper's ground-truth-box protocol);
2. segment every box on the image scaled to the segmenter's input, in one
   decoder call: the initial masks ``M``;
3. enlarge every box by 20 %, cut those ROIs out of the full-resolution
   image and re-segment them in one encoder and one decoder call: ``M'``;
4. CMRM turns ``M`` and ``M'`` into point prompts and decodes each crop
   again (``points=0`` skips this);
5. paste the crop masks back into the full-resolution mask;
6. measure every crack; ``result.overlay(image)`` blends the mask in.
"""

from __future__ import annotations

import os
import time
from pathlib import Path


import numpy as np
import torch

from .._checks import check_boxes, check_device, check_mask_threshold
from ..data.io import as_rgb_uint8
from ..errors import CheckpointError, ImageError, InputError, PromptError
from ..refine.kernel_head import KernelHead
from ..refine.refiner import CrackMaskRefiner
from ..segment.edge_sam import EdgeSAM
from .core import PipelineCore
from .precision import check_precision
from .result import Crack, CrackResult, measure_mask

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
SHIPPED = {"detector": "detector.pt", "segmenter": "segmenter.pt", "kernel_head": "kernel_head.pt",
           "hr_head": "hr_head.pt"}


class Pipeline:
    """The whole CrackESS chain.

    Args:
        segmenter: an :class:`EdgeSAM` (its ``img_size`` sets the working resolution).
        detector: a :class:`crackess.detect.YOLOv8`; optional when every call passes ``boxes``.
        kernel_head: CMRM's kernel head; without it CMRM uses ``fixed_kernel``.
        points: 0 (no refinement), 2, 4 or 6.
        max_boxes: detector boxes kept per image (top scores).
        conf, iou: detector thresholds.
        paste_chunk: initial (full-image) masks pasted back per step, for
            ``result.initial_mask`` (bounds memory on large images: one step
            holds ``paste_chunk x H x W`` floats). Refined crop masks are
            pasted one at a time.
        min_crack_area: instances smaller than this many pixels are not measured.
        fallback: a crop where CMRM finds no point keeps ``"initial"`` (``M``, the
            paper) or ``"recrop"`` (``M'``); see :class:`CrackMaskRefiner`. ``None`` (default):
            ``"recrop"`` with native-scale tiles, where ``M`` is the whole frame shrunk to the
            model size and far coarser than the tile's own ``M'``; ``"initial"`` in the paper's
            layout.
        max_downscale: segment at (near) native scale: the frame is cut into tiles of
            ``img_size * max_downscale`` original pixels, so no crack is shrunk by more than
            this factor (default 1: native pixels). ``None`` is the paper's layout: the whole
            image and each enlarged box are resized to ``img_size``, however large.
        det_tile: sliced detection: the detector runs on overlapping tiles of this many
            original pixels (resized to its input) and their boxes are merged by NMS.
            ``None`` takes the detector file's ``tile`` (or its input size); 0 runs it once on
            the whole letterboxed frame.
        mask_threshold: a pixel is crack where its logit is above this (0: probability 0.5,
            SAM's rule). The shipped weights carry their own (``from_pretrained``).
        hr_head: a :class:`~crackess.segment.HRMaskHead` that predicts each tile's mask at full
            tile resolution; without one, masks are the decoder's ``img_size / 4`` grid
            upsampled. Used with ``max_downscale`` only.
        cmrm_engine: the code that extracts CMRM's points: ``"auto"`` (default: OpenCV on a
            CPU, the batched tensor code on CUDA; an exported graph always holds the tensor
            code), ``"tensor"`` or ``"opencv"``. Both give the same points
            (:mod:`crackess.refine.engines`); :attr:`active_cmrm_engine` says which one runs.
        initial_mask: fill ``result.initial_mask`` with the mask before CMRM (default). With
            CMRM and the high-resolution head that costs one more head pass per tile; ``False``
            skips it, and ``initial_mask`` is then the final mask (as from the exported graph).
        precision: ``"fp32"`` (default) or ``"bf16"``: the segmenter under bf16 autocast, about
            twice as fast on CPUs with AVX512-BF16/AMX and on recent GPUs; refused where the
            hardware lacks native bf16 (:mod:`crackess.pipeline.precision`). The detector and
            CMRM's point extraction stay fp32.
    """

    def __init__(self, segmenter: EdgeSAM, detector=None, kernel_head: KernelHead | None = None, points: int = 4, *,
                 max_boxes: int = 32, conf: float = 0.25, iou: float = 0.7, det_imgsz: int | None = None,
                 fixed_kernel: int = 5, device: str | torch.device = "cpu", paste_chunk: int = 8,
                 min_crack_area: int = 16, merge_gap: int = 0, fallback: str | None = None,
                 max_downscale: float | None = 1.0, det_tile: int | None = None, hr_head=None,
                 mask_threshold: float = 0.0, cmrm_engine: str = "auto", precision: str = "fp32",
                 initial_mask: bool = True):
        if not isinstance(segmenter, EdgeSAM):
            raise InputError(f"segmenter must be an EdgeSAM, got {type(segmenter).__name__}")
        if points not in (0, 2, 4, 6):
            raise InputError(f"points must be 0, 2, 4 or 6, got {points!r}")
        if max_boxes < 1:
            raise InputError(f"max_boxes must be >= 1, got {max_boxes}")
        self.device = check_device(device)
        self.precision = check_precision(precision, self.device)
        # The caller's segmenter stays as it is (training mode, adapters, device); the pipeline runs
        # an inference copy with LoRA merged and conv+BN folded (`EdgeSAM.inference_copy`).
        self.segmenter = segmenter
        infer = segmenter.inference_copy().to(self.device)
        self.detector = detector.to(self.device).eval() if detector is not None else None
        self.kernel_head = kernel_head.to(self.device).eval() if kernel_head is not None else None
        self.points = points
        self.fixed_kernel = fixed_kernel
        if fallback is None:
            fallback = "initial" if max_downscale is None else "recrop"
        self.refiner = CrackMaskRefiner(infer, points=points, kernel_head=self.kernel_head,
                                        fixed_kernel=fixed_kernel, fallback=fallback, engine=cmrm_engine)
        self.fallback = fallback
        post = None
        if self.detector is not None:
            from ..detect import YOLOv8Postprocess

            post = YOLOv8Postprocess(conf, iou, max_boxes)
        imgsz = det_imgsz or (getattr(self.detector, "imgsz", None) or 640)
        if max_downscale is not None and not (isinstance(max_downscale, (int, float)) and 0.25 <= max_downscale <= 16):
            raise InputError(f"max_downscale must be a number in [0.25, 16] or None, got {max_downscale!r}")
        seg_tile = 0 if max_downscale is None else max(32, int(round(segmenter.img_size * max_downscale)))
        if det_tile is None:
            det_tile = int(getattr(self.detector, "tile", 0) or imgsz) if self.detector is not None else 0
        if not isinstance(det_tile, int) or isinstance(det_tile, bool) or not 0 <= det_tile <= 8192:
            raise InputError(f"det_tile must be an integer in [0, 8192] (0: whole frame), got {det_tile!r}")
        if hr_head is not None:
            from ..segment.hr_head import HRMaskHead

            if not isinstance(hr_head, HRMaskHead):
                raise InputError(f"hr_head must be an HRMaskHead, got {type(hr_head).__name__}")
        self.mask_threshold = check_mask_threshold(mask_threshold)
        self.hr_head, self.max_downscale, self.det_tile = hr_head, max_downscale, det_tile
        hr_infer = None
        if hr_head is not None:
            # BatchNorm folded: at full crop resolution it was a seventh of the pipeline's time
            hr_infer = hr_head.fused().to(self.device).to(memory_format=torch.channels_last)
            if hr_infer.point_prompt is not None:
                self.refiner.point_prompt = hr_infer.point_prompt
        self.core = PipelineCore(infer, self.refiner, self.detector, post, imgsz, det_tile=det_tile,
                                 seg_tile=seg_tile, hr_head=hr_infer, precision=self.precision,
                                 keep_initial=bool(initial_mask))
        self.max_boxes, self.conf, self.iou, self.det_imgsz = max_boxes, conf, iou, det_imgsz
        self.paste_chunk, self.min_crack_area, self.merge_gap = max(1, paste_chunk), min_crack_area, merge_gap

    @property
    def active_cmrm_engine(self) -> str:
        """``"tensor"`` or ``"opencv"``: the CMRM engine this pipeline runs on its device."""
        return self.refiner.active_engine(self.device)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_checkpoints(cls, segmenter: str | os.PathLike, detector: str | os.PathLike | None = None,
                         kernel_head: str | os.PathLike | None = None, lora: str | os.PathLike | None = None,
                         points: int = 4, img_size: int | None = None, hr_head: str | os.PathLike | None = None,
                         **kw) -> "Pipeline":
        """Build from files: official ``edge_sam.pth`` or crackess segmenter files, a YOLOv8
        ``best.pt`` (or state dict), an optional kernel head, ConvLoRA adapters and
        high-resolution mask head (``hr_head.pt``)."""
        seg = EdgeSAM.from_checkpoint(segmenter, img_size=img_size)
        if lora is not None:
            from ..layers.lora import load_lora_adapters, merge_conv_lora

            load_lora_adapters(seg.image_encoder, lora)
            merge_conv_lora(seg.image_encoder)
        det = None
        if detector is not None:
            from ..detect import YOLOv8

            det = YOLOv8.from_checkpoint(detector)
        head = KernelHead.from_checkpoint(kernel_head) if kernel_head is not None else None
        if hr_head is not None:
            from ..segment.hr_head import HRMaskHead

            kw["hr_head"] = hr_head if isinstance(hr_head, HRMaskHead) else HRMaskHead.from_checkpoint(hr_head)
        return cls(seg, det, head, points, **kw)

    @classmethod
    def from_pretrained(cls, points: int = 4, weights_dir: str | os.PathLike | None = None, **kw) -> "Pipeline":
        """The weights shipped in ``crackess/weights/`` (see its model card)."""
        folder = Path(weights_dir) if weights_dir else WEIGHTS_DIR
        paths = {k: folder / v for k, v in SHIPPED.items()}
        missing = [str(p.name) for k, p in paths.items() if k in ("detector", "segmenter") and not p.exists()]
        if missing:
            raise CheckpointError(f"shipped weights not found in {folder}: {', '.join(missing)}. Train your own "
                                  "(docs/finetuning.md, docs/detector.md) and use Pipeline.from_checkpoints")
        head = paths["kernel_head"] if paths["kernel_head"].exists() else None
        if "conf" not in kw:
            # the shipped detector carries the confidence threshold chosen for it on the val split
            from ..weights import read_checkpoint

            conf = read_checkpoint(paths["detector"]).get("meta", {}).get("conf")
            if isinstance(conf, float) and 0 < conf < 1:
                kw["conf"] = conf
        if "det_tile" not in kw:
            # and the tile size at which its training images' scale is matched (sliced detection)
            from ..weights import read_checkpoint

            tile = read_checkpoint(paths["detector"]).get("meta", {}).get("tile")
            if isinstance(tile, int) and not isinstance(tile, bool) and 32 <= tile <= 8192:
                kw["det_tile"] = tile
        if "hr_head" not in kw and paths["hr_head"].exists():
            kw["hr_head"] = paths["hr_head"]
        if "mask_threshold" not in kw and paths["hr_head"].exists():
            # the logit threshold chosen for the shipped segmenter and head on validation frames
            from ..weights import read_checkpoint

            thr = read_checkpoint(paths["hr_head"]).get("meta", {}).get("mask_threshold")
            if isinstance(thr, float) and -20 < thr < 20:
                kw["mask_threshold"] = thr
        return cls.from_checkpoints(paths["segmenter"], paths["detector"], head, points=points, **kw)

    # ------------------------------------------------------------------ calling
    def __call__(self, image, boxes=None, mm_per_px: float | None = None):
        """Run on one image or a batch.

        ``image``: ``(H, W, 3)`` uint8 RGB numpy (float on the 0..255 scale is
        accepted too), a ``(B, 3, H, W)`` tensor (uint8, or float 0..255), or a
        list of either. ``boxes``: optional ``(K, 4)`` XYXY original pixels for
        a single image (a list of them for a batch); they replace the
        detector. Returns a :class:`CrackResult`, or a list for batch input.
        """
        images, single = self._split(image)
        if boxes is not None and not single:
            if not isinstance(boxes, (list, tuple)) or len(boxes) != len(images):
                raise InputError(f"for {len(images)} images, boxes must be a list of {len(images)} (K, 4) arrays")
            box_list = list(boxes)
        else:
            box_list = [boxes] * len(images)
        results = [self._run_one(img, b, mm_per_px) for img, b in zip(images, box_list)]
        return results[0] if single else results

    @staticmethod
    def _split(image) -> tuple[list[np.ndarray], bool]:
        if isinstance(image, (list, tuple)):
            if not image:
                raise ImageError("empty image list")
            out = []
            for i, im in enumerate(image):
                parts, _ = Pipeline._split(im)
                out += parts
            return out, False
        if isinstance(image, torch.Tensor):
            t = image.detach().cpu()
            if t.dim() == 3:
                t = t[None]
            if t.dim() != 4 or t.shape[1] != 3:
                raise ImageError(f"tensor images must be (B, 3, H, W) RGB, got {tuple(image.shape)}")
            return [as_rgb_uint8(x.permute(1, 2, 0).numpy(), name=f"image[{i}]") for i, x in enumerate(t)], t.shape[0] == 1 and image.dim() == 3
        return [as_rgb_uint8(image)], True

    @torch.inference_mode()
    def _run_one(self, img: np.ndarray, boxes, mm_per_px) -> CrackResult:
        h, w = img.shape[:2]
        timings: dict[str, float] = {}
        dev = self.device
        image = torch.from_numpy(np.array(img, dtype=np.float32)).permute(2, 0, 1)[None].to(dev)
        t = time.perf_counter()
        if boxes is None:
            if self.detector is None:
                raise InputError("this pipeline has no detector: pass boxes=(K, 4) or build it with one")
            b, scores, valid = self.core.detect(image)
            b, scores = b[valid], scores[valid]
        else:
            try:
                arr = (boxes.detach().double().cpu().numpy() if isinstance(boxes, torch.Tensor)
                       else np.asarray(boxes, dtype=np.float64))
            except (TypeError, ValueError) as e:
                raise PromptError(f"boxes must be a numeric (K, 4) array of XYXY pixels: {e}") from None
            if arr.size == 0:
                b, scores = torch.zeros(0, 4, device=dev), torch.zeros(0, device=dev)
            else:
                b = torch.from_numpy(check_boxes(arr, (h, w))).float().to(dev)
                scores = torch.ones(len(b), device=dev)
            # degenerate boxes (zero width or height) cannot be segmented
            keep = ((b[:, 2] - b[:, 0]) >= 1) & ((b[:, 3] - b[:, 1]) >= 1)
            b, scores = b[keep][: self.max_boxes], scores[keep][: self.max_boxes]
        timings["detect"] = time.perf_counter() - t
        k = len(b)
        p = max(self.points, 0)
        if k == 0:
            empty = np.zeros((h, w), bool)
            return CrackResult(empty, empty.copy(), np.zeros((0, 4), np.float32), np.zeros(0, np.float32),
                               np.zeros((0, p, 2), np.float32), np.zeros((0, p), np.int64), [], timings, mm_per_px)

        t = time.perf_counter()
        segd = self.core.segment(image, b)
        timings["segment"] = time.perf_counter() - t
        t = time.perf_counter()
        thr = self.mask_threshold
        refined = (self.core.paste(segd, (h, w)) > thr).cpu().numpy() if self.points else None
        if refined is not None and not self.core.keep_initial:
            initial = refined.copy()      # the mask before CMRM was not computed
        else:
            initial = (self.core.paste(segd, (h, w), refined=False, chunk=self.paste_chunk) > thr).cpu().numpy()
        mask = initial.copy() if refined is None else refined
        timings["paste"] = time.perf_counter() - t
        pts = segd.points.cpu().numpy().astype(np.float32)
        labs = segd.labels.cpu().numpy().astype(np.int64)

        t = time.perf_counter()
        cracks = self._measure(mask, mm_per_px)
        timings["measure"] = time.perf_counter() - t
        return CrackResult(mask, initial, b.cpu().numpy().astype(np.float32), scores.cpu().numpy().astype(np.float32),
                           pts, labs, cracks, timings, mm_per_px)

    def _measure(self, mask: np.ndarray, mm_per_px) -> list[Crack]:
        return measure_mask(mask, mm_per_px, min_area=self.min_crack_area, merge_gap=self.merge_gap)


__all__ = ["Pipeline", "SHIPPED", "WEIGHTS_DIR"]
