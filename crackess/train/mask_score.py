"""Train the mask-quality score (``crackess train mask-score``) on cached box features.

The score is cheap by design: the detector and the segmenter are frozen, so every box's features
(:func:`~crackess.segment.mask_score.box_features`) and its target are computed once per training
frame and cached on disk; the head then trains for hundreds of epochs in seconds.

1. **Boxes and targets.** Each training frame (and, optionally, its mirror image and a copy with
   painted road markings) goes through the shipped chain at a low detector confidence, so the
   cache holds the near-misses a survey frame gives. A box's target is the Dice, inside the box,
   of the pipeline's mask with the true cracks: a box on no crack (painted markings, sealed cracks
   and joints of ``paveseg_preview``'s class maps, crack-free frames, the bonnet) scores 0.
2. **Cache.** One ``.npz`` per dataset in ``OUT/cache``, named by the dataset, the weights' hash
   and the settings; a run that stops keeps every finished set and rebuilds only the rest.
3. **Training.** Binary cross-entropy against the soft targets, each training set weighted
   equally; ``last.pt`` and ``metrics.csv`` every epoch.
4. **The cut.** ``min_mask_score`` is chosen on training frames the head did not see (a
   held-out fifth of the frames, by frame), as the cut with the highest mean per-frame Dice
   (a crack-free frame scores 1 when nothing is left on it); the head is then refitted on all
   frames. The frame Dice for any set of kept boxes is exact: each frame's predicted pixels are
   stored grouped by which boxes' regions cover them.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from .._files import to_json
from ..checkpoints import atomic_write_bytes
from ..data.augment import PaintedMarkings, SawCutJoints
from ..data.datasets import open_dataset
from ..errors import DataError, InputError
from ..pipeline.chain import WEIGHTS_DIR, Pipeline
from ..segment.mask_score import SCALAR_FEATURES, MaskScoreHead
from .common import MetricsLog, prepare_run_dir, save_training_state, seed_everything

#: Where a box counts as holding a crack for the reported box precision and recall: at least this many
#: true crack pixels, dilated by an elliptical kernel of this side, inside the box.
HAS_CRACK_PIXELS, HAS_CRACK_DILATION = 30, 9
MAX_BOXES_PER_FRAME = 62   # each box is one bit of a pixel's cover signature (int64)


@dataclass
class BoxSet:
    """Cached boxes of one or more datasets.

    Per box (``N`` rows): ``features (N, F)``, ``dice (N,)`` the target, ``has_crack (N,)`` bool,
    ``det_score (N,)``, ``frame (N,)`` the frame index, ``slot (N,)`` the box's bit in its frame's
    cover signatures. Per frame: ``frame_gt (M,)`` true crack pixels. Per pixel group:
    ``group_frame``, ``group_sig`` (bit ``k``: box ``k``'s region covers the group), ``group_pred``
    predicted pixels and ``group_tp`` of them true crack. After :meth:`concat`, ``set_index (N,)``
    and ``frame_set (M,)`` say which set a box and a frame came from.
    """

    features: np.ndarray
    dice: np.ndarray
    has_crack: np.ndarray
    det_score: np.ndarray
    frame: np.ndarray
    slot: np.ndarray
    frame_gt: np.ndarray
    group_frame: np.ndarray
    group_sig: np.ndarray
    group_pred: np.ndarray
    group_tp: np.ndarray
    set_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    frame_set: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __len__(self) -> int:
        return int(self.features.shape[0])

    @property
    def frames(self) -> int:
        return int(self.frame_gt.shape[0])

    def save(self, path: Path) -> None:
        buf = io.BytesIO()
        np.savez(buf, **asdict(self))
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: Path) -> "BoxSet":
        with np.load(path) as d:
            return cls(**{k: d[k] for k in d.files})

    @classmethod
    def concat(cls, sets: Sequence["BoxSet"]) -> "BoxSet":
        """One set of several, frame indices renumbered; ``set_index`` says which set a box came from."""
        out: dict[str, list[np.ndarray]] = {k: [] for k in asdict(sets[0])}
        off = 0
        for i, s in enumerate(sets):
            for k, v in asdict(s).items():
                if k in ("frame", "group_frame"):
                    v = v + off
                if k == "set_index":
                    v = np.full(len(s), i, np.int64)
                if k == "frame_set":
                    v = np.full(s.frames, i, np.int64)
                out[k].append(v)
            off += s.frames
        return cls(**{k: np.concatenate(v) for k, v in out.items()})

    def subset_frames(self, keep: np.ndarray) -> "BoxSet":
        """The frames where ``keep (M,)`` is true, renumbered."""
        new = np.cumsum(keep) - 1
        rows, groups = keep[self.frame], keep[self.group_frame]
        return BoxSet(self.features[rows], self.dice[rows], self.has_crack[rows], self.det_score[rows],
                      new[self.frame[rows]], self.slot[rows], self.frame_gt[keep], new[self.group_frame[groups]],
                      self.group_sig[groups], self.group_pred[groups], self.group_tp[groups],
                      self.set_index[rows] if len(self.set_index) else self.set_index,
                      self.frame_set[keep] if len(self.frame_set) else self.frame_set)

    def frame_dice(self, kept: np.ndarray) -> np.ndarray:
        """``(M,)`` each frame's Dice when only the boxes where ``kept (N,)`` is true keep their masks."""
        bits = np.zeros(self.frames, np.int64)
        np.bitwise_or.at(bits, self.frame[kept], np.left_shift(np.int64(1), self.slot[kept].astype(np.int64)))
        on = (self.group_sig & bits[self.group_frame]) != 0
        tp = np.bincount(self.group_frame[on], self.group_tp[on], minlength=self.frames)
        pred = np.bincount(self.group_frame[on], self.group_pred[on], minlength=self.frames)
        gt = self.frame_gt.astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.where(gt + pred > 0, 2 * tp / (gt + pred), 1.0)
        return d


def _targets(mask: np.ndarray, gt: np.ndarray, boxes: np.ndarray, rois: np.ndarray, ell: np.ndarray):
    """Per box: Dice inside it and whether it holds a crack; per frame: the pixel groups."""
    h, w = gt.shape
    gtd = cv2.dilate(gt.astype(np.uint8), ell) > 0
    dice, has = np.zeros(len(boxes)), np.zeros(len(boxes), bool)
    for k, (x0, y0, x1, y1) in enumerate(np.round(boxes).astype(int)):
        p, g = mask[y0:y1, x0:x1], gt[y0:y1, x0:x1]
        den = p.sum() + g.sum()
        dice[k] = 2 * (p & g).sum() / den if den else 0.0
        has[k] = gtd[y0:y1, x0:x1].sum() >= HAS_CRACK_PIXELS
    sig = np.zeros((h, w), np.int64)
    # the pipeline keeps a pixel where its centre lies in a kept box's enlarged region
    for k, (x0, y0, x1, y1) in enumerate(rois):
        r0, r1 = max(int(np.ceil(y0 - 0.5)), 0), int(np.ceil(y1 - 0.5))
        c0, c1 = max(int(np.ceil(x0 - 0.5)), 0), int(np.ceil(x1 - 0.5))
        sig[r0:r1, c0:c1] |= np.int64(1) << k
    pred_sig = sig[mask]
    us, counts = np.unique(pred_sig, return_counts=True)
    tp_sig = sig[mask & gt]
    ut, tcounts = np.unique(tp_sig, return_counts=True)
    tp = np.zeros(len(us), np.int64)
    tp[np.searchsorted(us, ut)] = tcounts
    return dice, has, us, counts, tp


@torch.inference_mode()
def collect_boxes(pipe: Pipeline, dataset, *, flip: bool = False, markings: bool = False, joints: bool = False,
                  seed: int = 0, progress: bool = True, desc: str = "boxes") -> BoxSet:
    """Run ``pipe`` (native-scale layout, ``points`` as built) on every frame of ``dataset`` and cache
    each detector box's features and target (module docstring). ``flip`` adds each frame's mirror
    image, ``markings`` a copy with painted road markings (:class:`~crackess.data.augment.PaintedMarkings`),
    ``joints`` a copy with slab joints cut across it (:class:`~crackess.data.augment.SawCutJoints`)."""
    core = pipe.core
    if core.seg_tile <= 0:
        raise InputError("the mask score reads native-scale tiles: build the pipeline with max_downscale set")
    if pipe.detector is None:
        raise InputError("collecting boxes needs a pipeline with a detector")
    thr = float(pipe.config.mask_threshold or 0.0)
    core.collect_box_features = True
    extras = [t for t, on in ((PaintedMarkings(p=1.0), markings), (SawCutJoints(p=1.0), joints)) if on]
    rng = np.random.default_rng(seed)
    ell = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (HAS_CRACK_DILATION, HAS_CRACK_DILATION))
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("features", "dice", "has_crack", "det_score", "frame", "slot")}
    groups: dict[str, list[np.ndarray]] = {k: [] for k in ("group_frame", "group_sig", "group_pred", "group_tp")}
    frame_gt: list[int] = []
    try:
        for i in tqdm(range(len(dataset)), desc=desc, disable=not progress, dynamic_ncols=True):
            smp = dataset[i]
            variants = [(smp.image, smp.mask)]
            if flip:
                variants.append((np.ascontiguousarray(smp.image[:, ::-1]), np.ascontiguousarray(smp.mask[:, ::-1])))
            for t in extras:
                made = t(smp, rng)
                variants.append((made.image, made.mask))
            for img, gt in variants:
                h, w = gt.shape
                fi = len(frame_gt)
                frame_gt.append(int(gt.sum()))
                image = torch.from_numpy(np.array(img, copy=True)).permute(2, 0, 1)[None].float()
                b, sc, valid = core.detect(image)
                b, sc = b[valid][:MAX_BOXES_PER_FRAME], sc[valid][:MAX_BOXES_PER_FRAME]
                if len(b) == 0:
                    continue
                segd = core.segment(image, b, scores=sc)
                if segd.box_features is None:        # no box reached a tile (all under 4 pixels)
                    continue
                mask = (core.paste(segd, (h, w)) > thr).numpy()
                assert segd.box_rois is not None
                dice, has, us, counts, tp = _targets(mask, gt, b.numpy(), segd.box_rois.numpy(), ell)
                k = len(b)
                rows["features"].append(segd.box_features.numpy().astype(np.float32))
                rows["dice"].append(dice.astype(np.float32))
                rows["has_crack"].append(has)
                rows["det_score"].append(sc.numpy().astype(np.float32))
                rows["frame"].append(np.full(k, fi, np.int64))
                rows["slot"].append(np.arange(k, dtype=np.int64))
                groups["group_frame"].append(np.full(len(us), fi, np.int64))
                groups["group_sig"].append(us)
                groups["group_pred"].append(counts.astype(np.int64))
                groups["group_tp"].append(tp)
    finally:
        core.collect_box_features = False
    nf = 2 * 256
    empty = {"features": np.zeros((0, nf), np.float32)}
    cat = {k: (np.concatenate(v) if v else empty.get(k, np.zeros(0))) for k, v in {**rows, **groups}.items()}
    return BoxSet(frame_gt=np.asarray(frame_gt, np.int64), **cat)


# ---------------------------------------------------------------------------------------------- training
@dataclass
class MaskScoreConfig:
    """Settings of :func:`train_mask_score` (``crackess train mask-score``).

    Attributes:
        data: training sets (``name:split`` or folders); never a validation set.
        out: run folder: ``cache/``, ``last.pt``, ``metrics.csv``, ``report.json``, ``mask_score.pt``.
        val: sets to report on (box precision and recall, frame Dice, crack-free frames with false
            cracks, before and after the cut); they never choose anything.
        weights_dir: the packed weights whose detector and segmenter make the boxes (default the
            shipped ones); the score belongs to those weights.
        conf: the detector confidence for training frames, below the pipeline's, so that the cache
            holds near-misses; validation sets use the weights' own.
        flip, markings, joints: add each training frame's mirror image / a copy with painted
            markings / a copy with slab joints.
        embeddings: also read the pooled image embeddings (``False``: the scalar features only).
        hidden, epochs, lr, weight_decay, batch: the head and its optimiser (AdamW).
        holdout: the share of training frames held out to choose ``min_mask_score``.
        seed, progress: as elsewhere.
    """

    data: list[str]
    out: str
    val: list[str] = field(default_factory=list)
    weights_dir: str | None = None
    conf: float = 0.05
    flip: bool = True
    markings: bool = True
    joints: bool = True
    embeddings: bool = True
    hidden: int = 64
    epochs: int = 200
    lr: float = 1e-3
    weight_decay: float = 1e-2
    batch: int = 128
    holdout: float = 0.2
    seed: int = 0
    progress: bool = True

    def __post_init__(self) -> None:
        if not self.data:
            raise InputError("give at least one training set (--data)")
        if not 0 < self.conf < 1:
            raise InputError(f"conf must be in (0, 1), got {self.conf!r}")
        if not 0 < self.holdout < 1:
            raise InputError(f"holdout must be in (0, 1), got {self.holdout!r}")
        for name in ("hidden", "epochs", "batch"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"{name} must be a positive integer, got {v!r}")
        if not self.lr > 0 or not self.weight_decay >= 0:
            raise InputError(f"lr must be > 0 and weight_decay >= 0, got {self.lr!r}, {self.weight_decay!r}")


def set_weights(boxes: BoxSet) -> np.ndarray:
    """Per-box loss weights: every training set, and within it boxes with and without a crack, weigh
    the same in total. Without this the head learns which dataset a box comes from (some sets are
    nearly all cracks) instead of what a crack looks like."""
    w = np.zeros(len(boxes))
    sets = boxes.set_index if len(boxes.set_index) else np.zeros(len(boxes), np.int64)
    groups = [(s, c) for s in np.unique(sets) for c in (False, True)]
    for s, c in groups:
        sel = (sets == s) & (boxes.has_crack == c)
        if sel.any():
            w[sel] = 1.0 / sel.sum()
    return w * len(w) / max(w.sum(), 1e-12)


def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` for the boolean ``labels`` (ties share their rank)."""
    labels = labels.astype(bool)
    if labels.all() or not labels.any():
        return float("nan")
    order = np.argsort(scores, kind="stable")
    ranks = np.empty(len(scores))
    ranks[order] = np.arange(1, len(scores) + 1)
    # average ranks over ties
    s_sorted = scores[order]
    _, start, counts = np.unique(s_sorted, return_index=True, return_counts=True)
    for a, c in zip(start, counts):
        if c > 1:
            ranks[order[a:a + c]] = ranks[order[a:a + c]].mean()
    pos = labels.sum()
    return float((ranks[labels].sum() - pos * (pos + 1) / 2) / (pos * (~labels).sum()))


def fit_head(boxes: BoxSet, cfg: MaskScoreConfig, log: Callable[..., None] | None = None,
             state: dict[str, Any] | None = None) -> MaskScoreHead:
    """Train a :class:`MaskScoreHead` on ``boxes`` (soft Dice targets, :func:`set_weights`)."""
    seed_everything(cfg.seed)
    x = torch.from_numpy(boxes.features).float()
    y = torch.from_numpy(boxes.dice).float().clamp(0, 1)
    w = torch.from_numpy(set_weights(boxes)).float()
    head = MaskScoreHead(embed_dim=(x.shape[1] - len(SCALAR_FEATURES)) // 2, hidden=cfg.hidden,
                         embeddings=cfg.embeddings)
    head.set_normalisation(x)
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = 0
    if state is not None:
        head.load_state_dict(state["head"])
        opt.load_state_dict(state["optimizer"])
        start = int(state["epoch"])
        torch.set_rng_state(state["rng"])
    gen = torch.Generator().manual_seed(cfg.seed)
    for epoch in range(start, cfg.epochs):
        head.train()
        perm = torch.randperm(len(x), generator=gen)
        total = 0.0
        for i in range(0, len(x), cfg.batch):
            idx = perm[i:i + cfg.batch]
            loss = (F.binary_cross_entropy_with_logits(head(x[idx]), y[idx], reduction="none") * w[idx]).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        if log is not None:
            head.eval()
            log(epoch + 1, total / max(len(x), 1), head, opt)
    return head.eval()


@torch.no_grad()
def predict(head: MaskScoreHead, boxes: BoxSet) -> np.ndarray:
    return head.score(torch.from_numpy(boxes.features).float()).numpy() if len(boxes) else np.zeros(0)


CUTS = np.round(np.arange(0.0, 0.81, 0.01), 2)


def frame_objective(boxes: BoxSet, kept: np.ndarray) -> tuple[float, float]:
    """``(dice, clean)`` when only ``kept`` boxes keep their masks: the mean Dice over frames with
    cracks and the share of crack-free frames left empty, each the mean over training sets (every
    set weighs the same)."""
    d = boxes.frame_dice(kept)
    cracked = boxes.frame_gt > 0
    fs = boxes.frame_set if len(boxes.frame_set) else np.zeros(boxes.frames, np.int64)
    dice, clean = [], []
    for s in np.unique(fs):
        sel = fs == s
        if (sel & cracked).any():
            dice.append(d[sel & cracked].mean())
        if (sel & ~cracked).any():
            clean.append((d[sel & ~cracked] >= 1).mean())
    return (float(np.mean(dice)) if dice else float("nan"), float(np.mean(clean)) if clean else float("nan"))


#: Cuts whose Dice on crack frames is within this of the best one tie; the tie goes to the cut
#: that leaves the most crack-free frames empty, then to the smallest cut.
DICE_TIE = 0.002


def choose_cut(boxes: BoxSet, scores: np.ndarray) -> tuple[float, tuple[float, float]]:
    """``(cut, (dice, clean))``: the cut of :data:`CUTS` with the best mean Dice on frames with
    cracks (:func:`frame_objective`); near-ties (:data:`DICE_TIE`) go to fewer false cracks on
    crack-free frames."""
    res = [(float(c), frame_objective(boxes, scores >= c if c > 0 else np.ones(len(boxes), bool))) for c in CUTS]
    best = max(np.nan_to_num(r[1][0], nan=0.0) for r in res)
    near = [r for r in res if np.nan_to_num(r[1][0], nan=0.0) >= best - DICE_TIE]
    return max(near, key=lambda r: (np.nan_to_num(r[1][1], nan=0.0), -r[0]))


def box_report(boxes: BoxSet, kept: np.ndarray) -> dict[str, float]:
    """Box precision and recall (a box is right when it holds a crack), frame Dice on frames with
    cracks, and crack-free frames where something is left."""
    d = boxes.frame_dice(kept)
    cracked = boxes.frame_gt > 0
    has = boxes.has_crack
    tp = int((kept & has).sum())
    return {"boxes": int(kept.sum()), "box_precision": tp / max(int(kept.sum()), 1),
            "box_recall": tp / max(int(has.sum()), 1),
            "dice_crack_frames": float(d[cracked].mean()) if cracked.any() else float("nan"),
            "free_frames": int((~cracked).sum()), "free_frames_with_cracks": int((d[~cracked] < 1).sum())}


def _slug(spec: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", spec)[-80:]


def _weights_hash(folder: Path) -> str:
    h = hashlib.sha256()
    for name in ("detector.pt", "segmenter.pt", "hr_head.pt"):
        p = folder / name
        if p.exists():
            h.update(name.encode())
            h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()[:12]


def cached_boxes(pipe: Pipeline, spec: str, cache: Path, key: dict[str, Any], *, flip: bool, markings: bool,
                 joints: bool, seed: int, progress: bool, log: Callable[[str], object]) -> BoxSet:
    """The cached :class:`BoxSet` of one dataset, built (and written atomically) when missing."""
    tag = hashlib.sha256(json.dumps({**key, "spec": spec, "flip": flip, "markings": markings, "joints": joints,
                                     "seed": seed},
                                    sort_keys=True).encode()).hexdigest()[:10]
    path = cache / f"{_slug(spec)}__{tag}.npz"
    if path.exists():
        try:
            return BoxSet.load(path)
        except (OSError, ValueError, KeyError, TypeError) as e:
            log(f"cache {path.name} is unreadable ({type(e).__name__}); rebuilding it")
    t0 = time.perf_counter()
    boxes = collect_boxes(pipe, open_dataset(spec), flip=flip, markings=markings, joints=joints, seed=seed,
                          progress=progress, desc=spec)
    boxes.save(path)
    log(f"cached {spec}: {len(boxes)} boxes on {boxes.frames} frames in {time.perf_counter() - t0:.0f} s")
    return boxes


def train_mask_score(cfg: MaskScoreConfig, log: Callable[[str], object] = print) -> dict[str, Any]:
    """Build the caches, train the head, choose its cut, and write ``OUT/mask_score.pt`` (with
    ``min_mask_score`` in its meta) and ``OUT/report.json``; returns the report."""
    out = prepare_run_dir(cfg.out, log)
    cache = out / "cache"
    cache.mkdir(exist_ok=True)
    folder = Path(cfg.weights_dir) if cfg.weights_dir else None
    wfolder = folder or WEIGHTS_DIR
    for name in ("detector.pt", "segmenter.pt"):
        if not (wfolder / name).exists():
            raise DataError(f"{wfolder} holds no {name}: --weights-dir must be a packed weights folder")
    # the score is trained on the chain without a score (every box kept) and without CMRM: one
    # head for every point variant reads the same tile features
    base = Pipeline.from_pretrained(points=0, weights_dir=folder, min_mask_score=0.0)
    train_pipe = base.with_config(conf=cfg.conf)
    key = {"weights": _weights_hash(wfolder), "conf": cfg.conf, "threshold": base.config.mask_threshold,
           "det_tile": base.config.det_tile, "fuse": base.config.fuse_boxes}
    sets = [cached_boxes(train_pipe, s, cache, key, flip=cfg.flip, markings=cfg.markings, joints=cfg.joints,
                         seed=cfg.seed, progress=cfg.progress, log=log) for s in cfg.data]
    vkey = {**key, "conf": base.config.conf}
    vals = {s: cached_boxes(base, s, cache, vkey, flip=False, markings=False, joints=False, seed=cfg.seed,
                            progress=cfg.progress, log=log) for s in cfg.val}
    boxes = BoxSet.concat(sets)
    if len(boxes) == 0 or not boxes.has_crack.any() or boxes.has_crack.all():
        raise DataError(f"the training sets gave {len(boxes)} boxes, {int(boxes.has_crack.sum())} of them on a "
                        "crack: the score needs boxes both on cracks and off them")
    rng = np.random.default_rng(cfg.seed)
    hold = rng.random(boxes.frames) < cfg.holdout
    metrics = MetricsLog(out)
    held = boxes.subset_frames(hold)
    last = out / "last.pt"

    def epoch_log(phase: str) -> Callable[..., None]:
        def f(epoch: int, loss: float, head: MaskScoreHead, opt) -> None:
            row: dict[str, Any] = {"phase": phase, "epoch": epoch, "loss": round(loss, 5)}
            if phase == "holdout":
                row["heldout_auc"] = round(auc(predict(head, held), held.has_crack), 4)
            metrics.append(row)
            save_training_state(last, {"phase": phase, "head": head.state_dict(), "optimizer": opt.state_dict()},
                                {"epoch": epoch, "rng": torch.get_rng_state()})
        return f

    metrics.rows = []
    log(f"training on {len(boxes)} boxes of {boxes.frames} frames ({int(boxes.has_crack.sum())} on a crack); "
        f"{int(hold.sum())} frames held out to choose the cut")
    head = fit_head(boxes.subset_frames(~hold), cfg, epoch_log("holdout"))
    s_held = predict(head, held)
    cut, objective = choose_cut(held, s_held)
    keep_all = frame_objective(held, np.ones(len(held), bool))
    log(f"held-out frames: AUC {auc(s_held, held.has_crack):.3f}, cut {cut:.2f}: Dice on crack frames "
        f"{keep_all[0]:.4f} -> {objective[0]:.4f}, crack-free frames left empty {keep_all[1]:.2f} -> "
        f"{objective[1]:.2f}")
    final = fit_head(boxes, cfg, epoch_log("all"))
    final.min_mask_score = cut
    final.save(out / "mask_score.pt", meta={"min_mask_score": cut, "trained_on": list(cfg.data)})
    report: dict[str, Any] = {"config": asdict(cfg), "boxes": len(boxes), "frames": boxes.frames,
                              "heldout": {"auc": auc(s_held, held.has_crack), "cut": cut,
                                          "objective_all_boxes": keep_all, "objective": objective},
                              "val": {}}
    for spec, v in vals.items():
        sv = predict(final, v)
        report["val"][spec] = {"auc": auc(sv, v.has_crack), "all_boxes": box_report(v, np.ones(len(v), bool)),
                               "scored": box_report(v, sv >= cut),
                               "perfect_verifier": box_report(v, v.has_crack)}
        r = report["val"][spec]
        log(f"{spec}: AUC {r['auc']:.3f}; Dice on crack frames {r['all_boxes']['dice_crack_frames']:.4f} -> "
            f"{r['scored']['dice_crack_frames']:.4f} (perfect verifier {r['perfect_verifier']['dice_crack_frames']:.4f}); "
            f"box precision {r['all_boxes']['box_precision']:.2f} -> {r['scored']['box_precision']:.2f}, recall "
            f"{r['scored']['box_recall']:.2f}; crack-free frames with cracks {r['all_boxes']['free_frames_with_cracks']}"
            f" -> {r['scored']['free_frames_with_cracks']} of {r['all_boxes']['free_frames']}")
    atomic_write_bytes(out / "report.json", to_json(report, indent=1, nonfinite="null").encode())
    return report


__all__ = ["BoxSet", "MaskScoreConfig", "collect_boxes", "fit_head", "choose_cut", "box_report", "train_mask_score",
           "auc", "set_weights", "frame_objective"]
