"""Fine-tune the EdgeSAM segmenter on crack masks (``crackess train segmenter``).

The paper's recipe (Section IV-C): ConvLoRA rank 8 on the image encoder's SE
and channel-mixer convs, DiceFocal loss, Adam lr 1e-4 without weight decay,
batch 4, 100 epochs, ground-truth box prompts. Each training sample is one
image with one of its crack boxes (jittered); the target is the crack mask
inside that box.

Runs on one process or under ``torchrun`` (DDP; gloo on CPU, nccl on GPU).
Every epoch writes ``last.pt`` (and ``best.pt`` when validation improves)
atomically; ``--resume`` continues from ``last.pt``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, Dataset
from torch.utils.data.distributed import DistributedSampler
from tqdm import tqdm

from .._files import to_json
from ..checkpoints import atomic_save, atomic_write_bytes, make_checkpoint, read_checkpoint
from ..data.augment import Compose, RandomScaleCrop, default_train_augment
from ..data.datasets import open_dataset
from ..errors import CheckpointError, InputError, PromptError
from ..layers.lora import inject_conv_lora, lora_config, lora_parameter_count, trainable_parameter_count
from ..refine.erosion import KERNEL_SIZES
from ..refine.refine_decoder import ARCH as REFINE_ARCH
from ..refine.refine_decoder import RefineDecoder
from ..refine.refiner import CrackMaskRefiner
from ..segment.edge_sam import EdgeSAM
from ..segment.hr_head import HRMaskHead
from .batches import Batch, cv2_resize_area, make_batch, sample_points  # noqa: F401 - re-exported
from .embedding_cache import EmbeddingCache, cache_key, coarse_scale, log_uniform, shrink_pad
from .common import (
    DistInfo,
    check_resume_settings,
    MetricsLog,
    check_probabilities,
    cleanup_distributed,
    prepare_run_dir,
    save_training_state,
    seed_everything,
    setup_distributed,
)
from .evaluate import evaluate_segmenter
from .losses import DiceFocalLoss
from .prompt_sampling import oracle_points, sample_error_points

MODES = ("lora", "full", "decoder", "refine")

#: CMRM's coarse view in training: the crop shrunk by a factor drawn from this range (the pipeline's
#: whole-frame view is 1.75x coarser than a native tile on a 448-px image, 7.5x on a 1920-px frame)
CMRM_COARSE_RANGE = (1.5, 8.0)


@dataclass
class SegmenterTrainConfig:
    """Settings of one fine-tuning run; defaults are the paper's. ``crackess train segmenter``
    has one flag per field (``--no-augment``, ``--no-box-jitter``, ``--no-progress`` and
    ``--cache-embeddings`` for ``augment``, ``box_jitter``, ``progress`` and ``cache_passes``).

    Attributes:
        data: training sets (``"name:split"`` specs or paths) or a ready dataset.
        out: run folder: ``last.pt`` / ``best.pt`` every epoch, ``metrics.csv`` / ``.json``.
        val: validation sets, or None for none.
        checkpoint: starting EdgeSAM weights (official ``edge_sam.pth`` or a crackess file);
            None starts from random weights.
        mode: ``"lora"`` (ConvLoRA adapters only, the paper), ``"full"`` (every weight),
            ``"decoder"`` (the mask decoder; the encoder frozen) or ``"refine"`` (CMRM's own
            decoder, :class:`~crackess.refine.RefineDecoder`, on CMRM's rounds and corrective
            rounds; the segmenter and the head stay frozen, so the masks without CMRM do not move).
        rank: ConvLoRA rank. train_bn: also train the encoder's BatchNorm affine parameters.
        train_decoder: also train the mask decoder in ``lora`` mode.
        epochs, batch_size (per process), lr (Adam, no weight decay): the optimisation.
        img_size: the model's input side (multiple of 32).
        amp: ``"auto"`` (fp16 on CUDA), ``"off"``, ``"fp16"`` or ``"bf16"``.
        device: ``"auto"``, ``"cpu"`` or a CUDA device. seed: every random choice.
        workers: DataLoader workers. augment: flips, colour and scale jitter.
        box_jitter: jitter the ground-truth box prompts.
        max_steps: cap on steps per epoch (quick runs). max_val: cap on validation images.
        resume: continue from ``out/last.pt`` (refused when a setting that shapes the run differs).
        progress: progress bars. data_root: where dataset specs are looked up.
        log_seen: write the sample indices each rank trained on.
        point_prompts: sample up to this many points with half of the box prompts.
        native_crops: ``img_size`` windows at the images' own scale instead of whole images.
        point_rounds: SAM-style rounds, each adding a point from the previous mask's error.
        hr_head: train the high-resolution head with the segmenter; hr_checkpoint: its start.
        negatives: share of samples prompted with a crack-free box and an empty target.
        markings: share of samples with painted road-marking bands (hard negatives).
        cmrm_round: also train on the crop refined by CMRM as the pipeline runs it.
        cache_passes: > 0 trains from the frozen encoder's outputs on this many augmentation
            passes, computed once (:mod:`~crackess.train.embedding_cache`; ``mode="decoder"``).
    """

    data: Sequence[str] | Dataset
    out: str
    val: Sequence[str] | Dataset | None = None
    checkpoint: str | None = None
    mode: str = "lora"
    rank: int = 8
    train_bn: bool = False
    train_decoder: bool = False
    epochs: int = 100
    batch_size: int = 4
    lr: float = 1e-4
    img_size: int = 1024
    amp: str = "auto"
    device: str = "auto"
    seed: int = 0
    workers: int = 0
    augment: bool = True
    box_jitter: bool = True
    max_steps: int | None = None
    max_val: int | None = None
    resume: bool = False
    progress: bool = True
    data_root: str | None = None
    log_seen: bool = False
    point_prompts: int = 0
    native_crops: bool = False
    point_rounds: int = 0
    hr_head: bool = False
    hr_checkpoint: str | None = None
    negatives: float = 0.0
    markings: float = 0.0
    cmrm_round: bool = False
    cache_passes: int = 0


class _Indexed(Dataset):
    """Yields ``(index, sample)`` so per-sample randomness can be seeded by index."""

    def __init__(self, ds):
        self.ds = ds

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        return i, self.ds[i]


def _collate(items):
    return items


class SegmenterForTraining(nn.Module):
    """encoder -> prompt encoder -> decoder (-> high-resolution head) on a batch.

    Returns ``(B, 1, S, S)`` logit maps, the last one the final prediction: round 0 uses
    the batch's prompts (a box, maybe sampled points); each of the
    ``point_rounds`` later rounds adds one point drawn from the error of the
    previous round's prediction against ``targets`` (SAM's interactive
    training, :func:`~crackess.train.prompt_sampling.sample_error_points`).
    The encoder runs once; only the prompt encoder, decoder and head repeat. With a head, the
    first and last rounds return its full-resolution logits, the others the upsampled decoder's.

    ``cmrm_round`` adds one more output: the crop refined by CMRM exactly as the pipeline does it,
    so the decoder learns the points CMRM gives it rather than only oracle error points. ``M'`` is
    the box-only prediction of round 0; ``M`` is the coarse mask the pipeline compares it with
    (the whole frame segmented at the model's input size), simulated by segmenting the crop
    shrunk by a random factor from ``coarse_range`` (no gradient: the pipeline takes ``M`` as
    given). Points are 2, 4 or 6 per step, the kernel a random one of the bank per crop.
    """

    def __init__(self, model: EdgeSAM, hr_head: nn.Module | None = None, point_rounds: int = 0,
                 cmrm_round: bool = False, coarse_range: tuple[float, float] = CMRM_COARSE_RANGE,
                 refine: RefineDecoder | None = None):
        super().__init__()
        self.model = model
        self.hr_head = hr_head
        self.point_rounds = int(point_rounds)
        self.cmrm_round = bool(cmrm_round)
        self.coarse_range = coarse_range
        self.refine = refine
        # the EdgeSAM CMRM prompts: the segmenter itself, or the refine decoder on its embeddings
        self._view = refine.bind(model) if refine is not None else None

    def forward(self, images: torch.Tensor, boxes: torch.Tensor, points: torch.Tensor | None = None,
                point_labels: torch.Tensor | None = None, targets: torch.Tensor | None = None,
                generator: torch.Generator | None = None, encoded: tuple[torch.Tensor, torch.Tensor] | None = None,
                coarse: tuple[torch.Tensor, torch.Tensor] | None = None) -> list[torch.Tensor]:
        """``encoded``: the frozen encoder's ``(emb, early)`` of ``images`` when the caller has them
        (:mod:`~crackess.train.embedding_cache`); ``coarse``: ``(emb (B, C, g, g), factors (B,))`` of
        CMRM's coarse view, from the same cache (otherwise it is computed here)."""
        if encoded is not None:
            emb, early = encoded
        elif self.hr_head is not None:
            emb, early = self.model.image_encoder.forward_with_early(images)
        else:
            emb, early = self.model.image_encoder(images), None
        if self._view is not None:
            if targets is None:
                raise PromptError("the refine decoder trains on CMRM's rounds, which need targets")
            return self._refine_rounds(images, emb, early, boxes, targets, generator, coarse)
        b = images.shape[0]
        if points is None:
            points = images.new_zeros(b, 0, 2)
            point_labels = torch.zeros(b, 0, dtype=torch.long, device=images.device)
        elif point_labels is None:
            raise PromptError("point_coords and point_labels must be given together")
        outs = []
        rounds = self.point_rounds if targets is not None else 0
        for r in range(rounds + 1):
            prompts = (points, point_labels) if points.shape[1] else None
            pp = getattr(self.hr_head, "point_prompt", None)
            extra = pp(points, point_labels, images.shape[-1]) if (pp is not None and prompts) else None
            low, _ = self.model.decode(emb, points=prompts, boxes=boxes, multimask_output=False, dense_extra=extra)
            up = F.interpolate(low, images.shape[-2:], mode="bilinear", align_corners=False)
            # The head is the costliest part at full resolution: it runs on the first and the last
            # round (the box-only and the fully prompted masks the pipeline uses); the rounds in
            # between train the decoder on its upsampled logits.
            if self.hr_head is not None and r in (0, rounds):
                outs.append(self.hr_head(images, early, low))
            if self.hr_head is None or 0 < r < rounds:
                outs.append(up)
            if r == 0:
                m2_low = low
            if r < rounds:
                assert targets is not None  # rounds > 0 only when targets are given
                pt, lb = sample_error_points(up.detach(), targets, generator=generator)
                points = torch.cat([points, pt], 1)
                point_labels = torch.cat([point_labels, lb], 1)
        if self.cmrm_round and targets is not None:
            outs.append(self._cmrm(images, emb, early, boxes, m2_low, generator, coarse))
        return outs

    def _refine_rounds(self, images, emb, early, boxes, targets, generator, coarse) -> list[torch.Tensor]:
        """``--mode refine``: the segmenter's box-only mask ``M'`` (frozen, as in the pipeline), then
        CMRM's refined crop and ``point_rounds`` corrective rounds, both decoded by the refine decoder
        from ``M'`` on (each round adds a point drawn from the previous mask's error)."""
        view = self._view
        assert view is not None
        with torch.no_grad():
            m2_low, _ = self.model.decode(emb, boxes=boxes, multimask_output=False)
        outs = [self._cmrm(images, emb, early, boxes, m2_low, generator, coarse)]
        b = images.shape[0]
        points = images.new_zeros(b, 0, 2)
        labels = torch.zeros(b, 0, dtype=torch.long, device=images.device)
        up = F.interpolate(m2_low, images.shape[-2:], mode="bilinear", align_corners=False)
        pp = getattr(self.hr_head, "point_prompt", None)
        for r in range(self.point_rounds):
            pt, lb = sample_error_points(up.detach(), targets, generator=generator)
            points, labels = torch.cat([points, pt], 1), torch.cat([labels, lb], 1)
            extra = pp(points, labels, images.shape[-1]) if pp is not None else None
            low, _ = view.decode(emb, points=(points, labels), boxes=boxes, multimask_output=False, dense_extra=extra)
            up = F.interpolate(low, images.shape[-2:], mode="bilinear", align_corners=False)
            last = r == self.point_rounds - 1
            outs.append(self.hr_head(images, early, low) if (self.hr_head is not None and last) else up)
        return outs

    def _coarse_mask(self, images: torch.Tensor, boxes: torch.Tensor, factor: float) -> torch.Tensor:
        """``(B, 1, L, L)`` logits of the crops segmented after shrinking them by ``factor``, mapped
        back onto the crop's own low-resolution grid (``M`` of CMRM)."""
        emb = self.model.image_encoder(shrink_pad(images, factor))
        f = coarse_scale(images.shape[-1], factor)
        return self._coarse_decode(emb, boxes, [f] * images.shape[0])

    def _coarse_decode(self, emb: torch.Tensor, boxes: torch.Tensor, scales: list[float]) -> torch.Tensor:
        """Decode the shrunk crops' embeddings ``(B, C, g, g)`` with the boxes scaled by each crop's
        ``scales`` and map the logits back onto the crop's own ``(L, L)`` grid."""
        f = torch.tensor(scales, dtype=boxes.dtype, device=boxes.device)[:, None]
        low, _ = self.model.decode(emb, boxes=boxes / f, multimask_output=False)
        n = low.shape[-1]
        outs = []
        for j, fj in enumerate(scales):
            keep = max(int(round(n / fj)), 1)
            outs.append(F.interpolate(low[j:j + 1, :, :keep, :keep], (n, n), mode="bilinear", align_corners=False))
        return torch.cat(outs)

    def _cmrm(self, images, emb, early, boxes, m2_low, generator, coarse=None, points: int | None = None
              ) -> torch.Tensor:
        """The crop refined by CMRM as the pipeline refines it; ``points`` 2, 4 or 6 (default: one
        of them at random), the kernel a random one of the bank."""
        dev = images.device
        u = torch.rand(2, generator=generator, device=dev).tolist()
        factor = log_uniform(self.coarse_range, u[0])
        if points is None:
            points = (2, 4, 6)[min(int(u[1] * 3), 2)]
        with torch.no_grad():
            if coarse is not None:
                s = images.shape[-1]
                m_low = self._coarse_decode(coarse[0], boxes, [coarse_scale(s, float(f)) for f in coarse[1].tolist()])
            else:
                m_low = self._coarse_mask(images, boxes, factor)
        refiner = CrackMaskRefiner(self._view if self._view is not None else self.model, points=points,
                                   fallback="recrop", deterministic=True)
        refiner.point_prompt = getattr(self.hr_head, "point_prompt", None)
        kidx = torch.randint(0, len(KERNEL_SIZES), (images.shape[0],), generator=generator, device=dev)
        out = refiner(emb, boxes, m_low, m2_low, kernel_index=kidx)
        if self.hr_head is not None:
            return self.hr_head(images, early, out.low_res)
        return F.interpolate(out.low_res, images.shape[-2:], mode="bilinear", align_corners=False)


def build_model(cfg: SegmenterTrainConfig, log) -> tuple[EdgeSAM, dict[str, int]]:
    if cfg.mode not in MODES:
        raise InputError(f"mode must be one of {MODES}, got {cfg.mode!r}")
    if cfg.checkpoint:
        model = EdgeSAM.from_checkpoint(cfg.checkpoint, img_size=cfg.img_size)
        if lora_config(model.image_encoder) is not None:
            raise CheckpointError("the starting checkpoint already has ConvLoRA adapters; pass the base model")
    else:
        model = EdgeSAM(img_size=cfg.img_size)
        if cfg.mode == "lora":
            log("warning: no --checkpoint; ConvLoRA on random weights only makes sense as a smoke test. "
                "Pass the official edge_sam.pth, or use --mode full to train from scratch.")
    enc_total = sum(p.numel() for p in model.image_encoder.parameters())
    for p in model.parameters():
        p.requires_grad_(cfg.mode == "full")
    if cfg.mode == "lora":
        inject_conv_lora(model.image_encoder, rank=cfg.rank, train_bn=cfg.train_bn)
    if cfg.mode == "refine":
        pass   # the segmenter stays frozen; the trainer copies its decoder into a RefineDecoder
    elif cfg.mode == "decoder" or cfg.train_decoder:
        for p in model.mask_decoder.parameters():
            p.requires_grad_(True)
        if cfg.point_prompts:
            # point and box embeddings live in the prompt encoder: train them with the decoder
            for p in model.prompt_encoder.parameters():
                p.requires_grad_(True)
    counts = {
        "encoder_params": enc_total,
        "lora_params": lora_parameter_count(model.image_encoder),
        "trainable_encoder": trainable_parameter_count(model.image_encoder),
        "trainable_total": trainable_parameter_count(model),
    }
    return model, counts


def build_hr_head(cfg: SegmenterTrainConfig):
    """The high-resolution mask head to train with the segmenter (``None`` unless asked for)."""
    if not (cfg.hr_head or cfg.hr_checkpoint):
        return None

    head = HRMaskHead.from_checkpoint(cfg.hr_checkpoint) if cfg.hr_checkpoint else HRMaskHead()
    for p in head.parameters():
        p.requires_grad_(cfg.mode != "refine")     # CMRM's decoder learns to feed the shipped head
    return head


def summary_lines(cfg: SegmenterTrainConfig, counts: dict[str, int], n_train: int, n_val: int, dist: DistInfo) -> list[str]:
    lines = [
        f"segmenter fine-tuning: mode={cfg.mode} rank={cfg.rank if cfg.mode == 'lora' else '-'} "
        f"train_bn={cfg.train_bn} img_size={cfg.img_size} device={dist.device} world={dist.world_size}",
        f"  encoder parameters:               {counts['encoder_params']:,}"
        + (" (frozen base)" if cfg.mode != "full" else ""),
        f"  ConvLoRA parameters:              {counts['lora_params']:,}",
        f"  trainable in the encoder:         {counts['trainable_encoder']:,}",
        f"  trainable in total:               {counts['trainable_total']:,}",
        f"  data: {n_train} train / {n_val} val images, batch {cfg.batch_size} per process, "
        f"{cfg.epochs} epochs, Adam lr {cfg.lr:g}",
    ]
    if cfg.mode == "lora":
        lines.append("  note: the paper's Table 4 lists 46,992 trainable parameters; that equals the encoder's "
                     "BatchNorm affine parameters, not rank-8 ConvLoRA (265,600). See docs/finetuning.md.")
    return lines


def _amp_dtype(cfg: SegmenterTrainConfig, device: torch.device):
    if cfg.amp == "off":
        return None
    if cfg.amp == "auto":
        return torch.float16 if device.type == "cuda" else None
    if cfg.amp in ("fp16", "bf16"):
        if cfg.amp == "fp16" and device.type != "cuda":
            raise InputError("--amp fp16 needs a CUDA device; use bf16 on CPU")
        return torch.float16 if cfg.amp == "fp16" else torch.bfloat16
    raise InputError(f"amp must be auto, off, fp16 or bf16, got {cfg.amp!r}")


def train_segmenter(cfg: SegmenterTrainConfig) -> dict[str, Any]:
    """Run the fine-tuning; returns the final summary (also in ``summary.json``)."""
    if cfg.batch_size < 1 or cfg.epochs < 1:
        raise InputError("batch_size and epochs must be >= 1")
    if not isinstance(cfg.point_rounds, int) or not 0 <= cfg.point_rounds <= 16:
        raise InputError(f"point_rounds must be in 0..16, got {cfg.point_rounds!r}")
    check_probabilities(cfg, "negatives", "markings")
    _check_cache_settings(cfg)
    dinfo = setup_distributed(cfg.device)
    try:
        return _train(cfg, dinfo)
    finally:
        cleanup_distributed()


def _check_cache_settings(cfg: SegmenterTrainConfig) -> None:
    """``cache_passes`` trains from stored encoder outputs, which are only right for a frozen encoder
    (BatchNorm statistics included) and fixed-size windows."""
    cp = cfg.cache_passes
    if isinstance(cp, bool) or not isinstance(cp, int) or not 0 <= cp <= 1000:
        raise InputError(f"cache_passes must be an integer in [0, 1000], got {cp!r}")
    if not cp:
        return
    wrong = [msg for bad, msg in ((cfg.mode not in ("decoder", "refine"), f"--mode decoder or refine (got {cfg.mode!r})"),
                                  (cfg.train_bn, "no --train-bn"), (not cfg.native_crops, "--native-crops"))
             if bad]
    if wrong:
        raise InputError("training from cached encoder outputs needs a frozen encoder and fixed windows: "
                         + ", ".join(wrong))


def _cached_inputs(windows, device) -> dict[str, Any]:
    """The keyword arguments of :class:`SegmenterForTraining` for a batch of cached windows."""
    stack = lambda name: torch.stack([getattr(w, name) for w in windows]).to(device)  # noqa: E731
    return {"encoded": (stack("emb"), stack("early")),
            "coarse": (stack("coarse"), torch.tensor([w.factor for w in windows]))}


def _train(cfg: SegmenterTrainConfig, dinfo: DistInfo) -> dict[str, Any]:
    import torch.distributed as dist  # only under torchrun: a plain run never initialises it

    log = (lambda msg: print(msg, flush=True)) if dinfo.is_main else (lambda msg: None)
    out = prepare_run_dir(cfg.out, log) if dinfo.is_main else Path(cfg.out)
    seed_everything(cfg.seed)
    train_tf, val_tf = _transforms(cfg)
    train_ds = _dataset(cfg.data, cfg, train_tf)
    val_ds = _dataset(cfg.val, cfg, val_tf) if cfg.val else None
    model, counts = build_model(cfg, log)
    model.to(dinfo.device)
    hr = build_hr_head(cfg)
    if hr is not None:
        hr.to(dinfo.device)
        counts["hr_head_params"] = sum(p.numel() for p in hr.parameters())
    refine = RefineDecoder.from_segmenter(model).to(dinfo.device) if cfg.mode == "refine" else None
    if refine is not None:
        counts["refine_decoder_params"] = counts["trainable_total"] = sum(p.numel() for p in refine.parameters())
    for line in summary_lines(cfg, counts, len(train_ds), len(val_ds) if val_ds else 0, dinfo):
        log(line)

    params = [p for p in model.parameters() if p.requires_grad]
    if hr is not None:
        params += [p for p in hr.parameters() if p.requires_grad]
    if refine is not None:
        params += list(refine.parameters())
    if not params:
        raise InputError("nothing to train: every parameter is frozen")
    optimizer = torch.optim.Adam(params, lr=cfg.lr, weight_decay=0.0)
    amp_dtype = _amp_dtype(cfg, dinfo.device)
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
    loss_fn = DiceFocalLoss()

    metrics_log = MetricsLog(out) if dinfo.is_main else None
    start_epoch, best, history = 0, -1.0, []
    last_path, best_path = out / "last.pt", out / "best.pt"
    if cfg.resume and last_path.exists():
        state = read_checkpoint(last_path)
        ts = state.get("train_state")
        if not ts:
            raise CheckpointError(f"{last_path} has no training state to resume from")
        check_resume_settings(ts.get("config") or {}, _plain(cfg), RESUME_SETTINGS, str(last_path))
        if refine is not None:
            refine.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state["state_dict"].items()})
        else:
            _load_trainable(model, state["state_dict"])
        if hr is not None:
            hr_state = ts.get("hr_head")
            if not isinstance(hr_state, dict):
                raise CheckpointError(f"{last_path} was written without --hr-head; resume without it or start anew")
            hr.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in hr_state.items()})
        optimizer.load_state_dict(ts["optimizer"])
        start_epoch, best = int(ts["epoch"]) + 1, float(ts["best"])
        log(f"resumed from {last_path} (epoch {ts['epoch']} done, best val dice {best:.4f})")
        if metrics_log is not None:
            metrics_log.truncate_after(ts["epoch"])

    cache = None
    if cfg.cache_passes:
        if dinfo.distributed:
            raise InputError("training from cached encoder outputs runs in one process; run it without torchrun")
        key = cache_key(cfg.checkpoint, _plain(cfg)["data"],
                        {k: getattr(cfg, k) for k in ("img_size", "augment", "markings", "native_crops", "data_root")})
        cache = EmbeddingCache.build(out / "embeddings", model, train_ds, cfg.cache_passes, key=key,
                                     coarse_range=CMRM_COARSE_RANGE, seed=cfg.seed, device=dinfo.device,
                                     progress=cfg.progress, log=log)
    net: nn.Module = SegmenterForTraining(model, hr, cfg.point_rounds, cfg.cmrm_round or refine is not None,
                                          CMRM_COARSE_RANGE, refine=refine)
    if dinfo.distributed:
        net = nn.parallel.DistributedDataParallel(
            net, device_ids=[dinfo.device.index] if dinfo.device.type == "cuda" else None,
            find_unused_parameters=cfg.mode == "full" or bool(cfg.point_prompts),
        )
    def make_loader(ds) -> tuple[DistributedSampler[int], DataLoader]:
        smp: DistributedSampler[int] = DistributedSampler(_Indexed(ds), num_replicas=dinfo.world_size,
                                                          rank=dinfo.rank, shuffle=True, seed=cfg.seed, drop_last=True)
        return smp, DataLoader(_Indexed(ds), batch_size=cfg.batch_size, sampler=smp, num_workers=cfg.workers,
                               collate_fn=_collate, drop_last=True)

    sampler, loader = make_loader(train_ds)
    if len(loader) == 0:
        raise InputError(f"{len(train_ds)} training images are fewer than one global batch of "
                         f"{cfg.batch_size * dinfo.world_size}")

    summary: dict[str, Any] = {}
    for epoch in range(start_epoch, cfg.epochs):
        if cache is not None:
            # epoch e trains on pass e mod passes: the windows an uncached run would see then
            sampler, loader = make_loader(cache.view(epoch % cache.passes))
        sampler.set_epoch(epoch)
        train_ds.set_epoch(epoch)
        _set_train_mode(model, cfg)
        if hr is not None:
            hr.train(cfg.mode != "refine")
        if refine is not None:
            refine.train()
        gen = torch.Generator(device=dinfo.device).manual_seed(cfg.seed * 1000 + epoch)
        t0, seen, loss_sum, steps = time.perf_counter(), 0, 0.0, 0
        n_steps = len(loader) if cfg.max_steps is None else min(len(loader), cfg.max_steps)
        bar = tqdm(total=n_steps, desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not (cfg.progress and dinfo.is_main),
                   dynamic_ncols=True, leave=False)
        seen_idx: list[int] = []
        for items in loader:
            if steps >= n_steps:
                break
            seen_idx += [int(i) for i, _ in items]
            cached: dict[str, Any] = {}
            if cache is not None:
                cached = _cached_inputs([w for _, w in items], dinfo.device)
                items = [(i, w.sample) for i, w in items]
            batch = make_batch(items, model, cfg.seed, epoch, cfg.box_jitter, dinfo.device, cfg.point_prompts,
                               cfg.negatives)
            with torch.autocast(dinfo.device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None):
                outs = net(batch.images, batch.boxes, batch.points, batch.point_labels, batch.targets, gen, **cached)
            # torch.stack keeps the sum a tensor for the type checker (sum() starts from the int 0)
            loss = torch.stack([loss_fn(o.float(), batch.targets, batch.weights) for o in outs]).sum() / len(outs)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"loss became {loss.item()} at epoch {epoch + 1} step {steps + 1}")
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(optimizer)
            scaler.update()
            steps += 1
            seen += len(items) * dinfo.world_size
            loss_sum += loss.item()
            bar.set_postfix(loss=f"{loss_sum / steps:.4f}", img_s=f"{seen / (time.perf_counter() - t0):.2f}")
            bar.update(1)
        bar.close()
        if cfg.log_seen:
            atomic_write_bytes(Path(cfg.out) / f"seen_rank{dinfo.rank}_epoch{epoch}.json", to_json(seen_idx).encode())
        train_loss = loss_sum / max(steps, 1)
        if dinfo.distributed:
            t = torch.tensor([train_loss], device=dinfo.device)
            dist.all_reduce(t)
            train_loss = float(t) / dinfo.world_size
        row: dict[str, Any] = {"epoch": epoch, "train_loss": train_loss, "steps": steps,
                               "img_per_s": seen / max(time.perf_counter() - t0, 1e-9)}
        if val_ds is not None and dinfo.is_main and (cfg.native_crops or hr is not None):
            row.update(validate_crops(model, hr, val_ds, cfg, dinfo.device, refine=refine))
        elif val_ds is not None and dinfo.is_main:
            rep = evaluate_segmenter(model, val_ds, max_images=cfg.max_val, progress=False)
            row.update({f"val_{k}": v for k, v in rep.flat().items()})
        # the refine decoder is chosen by what it changes: the Dice of CMRM's refined crops
        val_dice = row.get("val_dice_cmrm4" if refine is not None else "val_dice_per_image", -train_loss)
        if dinfo.is_main:
            improved = val_dice > best
            best = max(best, val_dice)
            ckpt = _checkpoint(model, cfg, counts, epoch) if refine is None else \
                make_checkpoint(REFINE_ARCH, refine.state_dict(), refine.config,
                                {"epoch": epoch, "mode": cfg.mode, "data": _plain(cfg)["data"], "counts": counts})
            extra_state = {"hr_head": hr.state_dict()} if hr is not None else {}
            save_training_state(last_path, ckpt, {"optimizer": optimizer.state_dict(), "epoch": epoch, "best": best,
                                                  "config": _plain(cfg), **extra_state})
            if hr is not None:
                hr.save(out / "hr_head_last.pt", meta={"epoch": epoch})
            if improved:
                atomic_save(ckpt, best_path)
                if hr is not None:
                    hr.save(out / "hr_head_best.pt", meta={"epoch": epoch})
            assert metrics_log is not None  # the main rank always has one
            metrics_log.append(row)
            log(f"epoch {epoch + 1}/{cfg.epochs}: loss {train_loss:.4f}" +
                (f", val dice {row['val_dice_per_image']:.4f} (per image) / {row['val_dice_pooled']:.4f} (pooled)"
                 if "val_dice_pooled" in row else
                 f", val dice {row['val_dice_per_image']:.4f} (per crop)" if "val_dice_per_image" in row else "") +
                (f", with 4 oracle points {row['val_dice_oracle4']:.4f}" if "val_dice_oracle4" in row else "") +
                (f", refined by CMRM (4 points) {row['val_dice_cmrm4']:.4f}" if "val_dice_cmrm4" in row else ""))
        history.append(row)
        if dinfo.distributed:
            dist.barrier()
    summary = {"epochs_run": len(history), "history": history, "counts": counts, "best_val_dice": best,
               "out": str(out)}
    if dinfo.is_main:
        atomic_write_bytes(out / "summary.json", to_json(summary, indent=1, nonfinite="null", default=str).encode())
    return summary


def _transforms(cfg: SegmenterTrainConfig):
    """Train and val transforms. With ``native_crops`` every sample is an ``img_size`` window at
    (near) the image's own scale (train: scale jitter 0.75..1.33; val: scale 1, seeded windows), so
    the model learns cracks at the width it will see in the pipeline's native-scale tiles."""
    if not cfg.native_crops:
        return (default_train_augment(markings=cfg.markings) if cfg.augment else None), None
    train = default_train_augment(cfg.img_size, markings=cfg.markings) if cfg.augment else \
        Compose([RandomScaleCrop(cfg.img_size)])
    return train, Compose([RandomScaleCrop(cfg.img_size, scale=(1.0, 1.0))])


@torch.no_grad()
def validate_crops(model: EdgeSAM, hr, val_ds, cfg: SegmenterTrainConfig, device, points: int = 4,
                   refine: RefineDecoder | None = None) -> dict[str, float]:
    """Per-crop Dice on val windows: the box alone, and the box plus ``points`` oracle points drawn
    from the ground-truth errors of the box-only mask (does the decoder listen to points?).

    With ``refine`` (``--mode refine``), also ``val_dice_cmrm4``: the crop refined by CMRM with 4
    points through the refine decoder (the coarse view and kernel drawn from a fixed seed, so
    epochs compare), which picks ``best.pt`` in that mode."""
    was = model.training
    model.eval()
    was_hr = hr.training if hr is not None else False
    was_rd = refine.training if refine is not None else False
    if hr is not None:
        hr.eval()
    if refine is not None:
        refine.eval()
    cm_net = SegmenterForTraining(model, hr, 0, coarse_range=CMRM_COARSE_RANGE, refine=refine) \
        if refine is not None else None
    gen_c = torch.Generator(device=device).manual_seed(4321)
    dice_cmrm: list[float] = []
    n = len(val_ds) if cfg.max_val is None else min(cfg.max_val, len(val_ds))
    gen = torch.Generator(device=device).manual_seed(1234)
    dice_box: list[float] = []
    dice_orc: list[float] = []
    net = SegmenterForTraining(model, hr, 0)
    for i in range(n):
        batch = make_batch([(i, val_ds[i])], model, cfg.seed, 0, False, device)
        if float(batch.targets.sum()) < 1:
            continue
        # the encoder once per crop: the box-only, oracle-point and CMRM passes share its output
        enc = model.image_encoder.forward_with_early(batch.images)
        out0 = net(batch.images, batch.boxes, encoded=enc)[-1]
        pts, labs = oracle_points(out0, batch.targets, points, generator=gen)
        out4 = net(batch.images, batch.boxes, pts, labs, encoded=enc)[-1]
        pairs = [(out0, dice_box), (out4, dice_orc)]
        if cm_net is not None:
            emb, early = enc
            m2_low, _ = model.decode(emb, boxes=batch.boxes, multimask_output=False)
            pairs.append((cm_net._cmrm(batch.images, emb, early, batch.boxes, m2_low, gen_c, points=4), dice_cmrm))
        for out, acc in pairs:
            p, t = (out > 0).float(), (batch.targets > 0.5).float()
            acc.append(float(2 * (p * t).sum() / (p.sum() + t.sum()).clamp(min=1)))
    model.train(was)
    if hr is not None:
        hr.train(was_hr)
    if refine is not None:
        refine.train(was_rd)
    if not dice_box:
        return {}
    out = {"val_dice_per_image": float(np.mean(dice_box)), f"val_dice_oracle{points}": float(np.mean(dice_orc)),
           "val_crops": len(dice_box)}
    if dice_cmrm:
        out["val_dice_cmrm4"] = float(np.mean(dice_cmrm))
    return out


def _dataset(spec, cfg: SegmenterTrainConfig, transform):
    """Dataset specs are opened here; a ready dataset object is used as it is."""
    if isinstance(spec, Dataset):
        return spec
    return open_dataset(list(spec) if not isinstance(spec, str) else spec, data_root=cfg.data_root, seed=cfg.seed,
                        transform=transform)


def _set_train_mode(model: EdgeSAM, cfg: SegmenterTrainConfig) -> None:
    if cfg.mode == "refine":
        model.eval()      # frozen: the pipeline's first pass, exactly
        return
    model.train()
    if cfg.mode != "full" and not cfg.train_bn:
        # A frozen backbone keeps its running BatchNorm statistics; batch
        # statistics of 4 crack crops would drift them away from the pretrained ones.
        model.image_encoder.eval()


def _load_trainable(model: EdgeSAM, sd: dict[str, torch.Tensor]) -> None:
    own = model.state_dict()
    missing = [k for k in own if k not in sd and not k.endswith("num_batches_tracked")]
    if missing:
        raise CheckpointError(f"resume checkpoint lacks {len(missing)} keys, e.g. {missing[:3]}")
    model.load_state_dict({k: sd.get(k, own[k]) for k in own})


def _checkpoint(model: EdgeSAM, cfg: SegmenterTrainConfig, counts: dict, epoch: int) -> dict[str, Any]:
    config: dict[str, Any] = {"upsample_mode": model.image_encoder.upsample_mode, "img_size": model.img_size}
    if lora_config(model.image_encoder):
        config["lora"] = lora_config(model.image_encoder)
    data = cfg.data if isinstance(cfg.data, (str, list, tuple)) else repr(cfg.data)
    meta = {"epoch": epoch, "mode": cfg.mode, "data": data, "counts": counts}
    return make_checkpoint("edgesam", model.state_dict(), config, meta)


#: The settings a resume must keep: they shape the data, the model or the optimisation.
RESUME_SETTINGS = ("data", "checkpoint", "mode", "rank", "train_bn", "train_decoder", "batch_size", "lr", "img_size",
                   "amp", "seed", "augment", "box_jitter", "point_prompts", "native_crops", "point_rounds",
                   "negatives", "markings", "cmrm_round", "cache_passes")



def _plain(cfg: SegmenterTrainConfig) -> dict:
    """Config as plain data (weights-only loadable); dataset objects become their repr."""
    out = {}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = repr(v) if isinstance(v, Dataset) else (list(v) if isinstance(v, tuple) else v)
    return out


__all__ = ["SegmenterTrainConfig", "train_segmenter", "make_batch", "SegmenterForTraining", "build_model",
           "build_hr_head", "validate_crops"]
