"""Pieces every trainer shares: distributed set-up, run folders, logs, checkpoints."""

from __future__ import annotations

import csv
import io
import json
import os
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.distributed as dist

from .._files import remove_stale_temps, to_json
from ..checkpoints import atomic_save, atomic_write_bytes, ensure_writable_dir
from ..errors import InputError


@dataclass
class DistInfo:
    """Where this process sits in a ``torchrun`` job (world 1 without one)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def setup_distributed(device: str = "auto") -> DistInfo:
    """Initialise ``torch.distributed`` from torchrun's environment, if present.

    gloo on CPU, nccl on CUDA. Without ``WORLD_SIZE`` (or with 1) this is a
    no-op and returns a single-process :class:`DistInfo`.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise InputError("--device cuda was asked for, but CUDA is not available")
        dev = torch.device("cuda", local if device == "cuda" else torch.device(device).index or 0)
        torch.cuda.set_device(dev)
    elif device == "cpu":
        dev = torch.device("cpu")
    else:
        raise InputError(f"device must be auto, cpu or cuda[:N], got {device!r}")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return DistInfo(rank, world, local, dev)


def cleanup_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def check_probabilities(cfg: Any, *names: str) -> None:
    """Raise :class:`InputError` unless every named field of ``cfg`` is a number in [0, 1]."""
    for name in names:
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
            raise InputError(f"{name} must be a probability in [0, 1], got {v!r}")


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def prepare_run_dir(out: str | os.PathLike, log: Callable[[str], object] | None = None) -> Path:
    """Create the run folder, failing early with a clear error if it is not writable, and delete
    the temporary files of a write that a killed run left there (only the main process of a run
    calls this, before it writes anything)."""
    p = ensure_writable_dir(out, "run folder")
    gone = remove_stale_temps(p)
    if gone and log is not None:
        log(f"removed {len(gone)} temporary file(s) left by an interrupted write in {p}")
    return p


class MetricsLog:
    """Per-epoch metrics as ``metrics.csv`` and ``metrics.json``, rewritten atomically.

    On resume the rows after the resumed epoch are dropped, so a crash
    between a log write and a checkpoint write never leaves duplicates.
    """

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.rows: list[dict[str, Any]] = []
        jp = self.folder / "metrics.json"
        if jp.exists():
            try:
                self.rows = json.loads(jp.read_text())
            except (OSError, ValueError):
                self.rows = []

    def truncate_after(self, epoch: int) -> None:
        self.rows = [r for r in self.rows if r.get("epoch", -1) <= epoch]

    def append(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        self.flush()

    def flush(self) -> None:
        atomic_write_bytes(self.folder / "metrics.json", to_json(self.rows, indent=1, nonfinite="null").encode())
        keys: list[str] = []
        for r in self.rows:
            keys += [k for k in r if k not in keys]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=keys)
        w.writeheader()
        w.writerows(self.rows)
        atomic_write_bytes(self.folder / "metrics.csv", buf.getvalue().encode())


def check_resume_settings(saved: dict[str, Any], current: dict[str, Any], keys: tuple[str, ...], source: str) -> None:
    """Refuse a resume whose settings differ from the run's in ``keys`` (those that shape the data or
    the optimisation), naming each difference: the optimiser state and the data order would be
    the old run's, so the new values would be logged and not used. Raising the number of epochs
    is what a resume is for and is not among them."""
    diff = [f"{k} {saved[k]!r} -> {current[k]!r}" for k in keys if k in saved and k in current
            and saved[k] != current[k]]
    if diff:
        raise InputError(f"cannot resume from {source} with other settings than it was trained with "
                         f"({'; '.join(diff)}): resume with the same ones, or train into another folder")


def save_training_state(path: Path, checkpoint: dict[str, Any], train_state: dict[str, Any]) -> None:
    """One atomic file: a loadable model checkpoint plus what resume needs."""
    obj = dict(checkpoint)
    obj["train_state"] = train_state
    atomic_save(obj, path)


__all__ = ["DistInfo", "setup_distributed", "cleanup_distributed", "seed_everything", "prepare_run_dir", "MetricsLog",
           "save_training_state", "check_resume_settings"]
