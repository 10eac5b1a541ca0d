"""Test helpers: tolerances, and trainer-format files built without ultralytics.

``build_trainer_file`` writes a checkpoint laid out like the ultralytics
trainer's (CHECKPOINT_FORMAT.md): a pickled ``DetectionModel`` whose modules
carry the upstream class paths. The classes are empty stand-ins registered
under fake ``ultralytics.*`` modules only while pickling; our YOLOv8 modules
have the same attribute layout, so their ``__class__`` is swapped in a copy.
"""

from __future__ import annotations

import copy
import io
import sys
import types
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch import nn

from crackess.detect import model as ym


def tol_excess(ours: torch.Tensor, ref: torch.Tensor) -> float:
    """max(|ours - ref| - (1e-4 + 1e-5·|ref|)); <= 0 means within the issue's tolerance."""
    return float(((ours - ref).abs() - (1e-4 + 1e-5 * ref.abs())).max())


_FAKE_CLASSES = {
    "ultralytics.nn.modules.conv": ["Conv", "Concat"],
    "ultralytics.nn.modules.block": ["C2f", "Bottleneck", "SPPF", "DFL"],
    "ultralytics.nn.modules.head": ["Detect"],
    "ultralytics.nn.tasks": ["DetectionModel"],
    "ultralytics.utils": ["IterableSimpleNamespace"],
    "ultralytics.utils.loss": ["v8DetectionLoss", "BboxLoss"],
    "ultralytics.utils.tal": ["TaskAlignedAssigner"],
}


@contextmanager
def fake_ultralytics():
    """Register stand-in ``ultralytics.*`` modules so pickle can name the classes."""
    saved = {k: v for k, v in sys.modules.items() if k == "ultralytics" or k.startswith("ultralytics.")}
    classes = {}
    try:
        for modname, names in _FAKE_CLASSES.items():
            parts = modname.split(".")
            for i in range(1, len(parts) + 1):
                sys.modules.setdefault(".".join(parts[:i]), types.ModuleType(".".join(parts[:i])))
            mod = sys.modules[modname]
            for name in names:
                if name == "IterableSimpleNamespace":
                    base = (types.SimpleNamespace,)
                elif modname.startswith("ultralytics.nn"):
                    base = (nn.Module,)
                else:
                    base = (object,)
                cls = type(name, base, {"__module__": modname, "__qualname__": name})
                setattr(mod, name, cls)
                classes[name] = cls
        yield classes
    finally:
        for k in [k for k in sys.modules if k == "ultralytics" or k.startswith("ultralytics.")]:
            del sys.modules[k]
        sys.modules.update(saved)


def _as_upstream(model: ym.YOLOv8, classes) -> nn.Module:
    m = copy.deepcopy(model).half()
    layers = []
    for layer in m.model:
        if isinstance(layer, ym.Upsample):
            layer = nn.Upsample(None, 2, "nearest")
        layers.append(layer)
    for layer in layers:
        for sub in layer.modules():
            name = type(sub).__name__
            if type(sub).__module__.startswith("crackess.") and name in classes:
                sub.__class__ = classes[name]
    root = classes["DetectionModel"].__new__(classes["DetectionModel"])
    nn.Module.__init__(root)
    root.model = nn.Sequential(*layers)
    root.yaml = {"nc": model.nc, "scale": model.scale, "yaml_file": f"yolov8{model.scale}.yaml", "channels": 3,
                 "backbone": [[-1, 1, "Conv", [64, 3, 2]]], "head": [[[15, 18, 21], 1, "Detect", ["nc"]]]}
    root.names = dict(model.names)
    root.nc = model.nc
    root.stride = torch.tensor([8.0, 16.0, 32.0])
    root.args = classes["IterableSimpleNamespace"](imgsz=640, epochs=3, batch=16, data="crack.yaml")
    root.save = [4, 6, 9, 12, 15, 18, 21]
    root.inplace = True
    return root


def build_trainer_file(path: Path, model: ym.YOLOv8, kind: str = "mid84", prefix: str = "archive") -> Path:
    """Write a trainer-format file.

    * ``"final84"``: 8.4 final (``model`` set, ``ema`` None, no optimizer);
    * ``"mid84"``: 8.4 mid-training (``model=None``, weights in ``ema``, optimizer
      state with numpy float64 learning rates, ``IterableSimpleNamespace`` args);
    * ``"mid80"``: 8.0 mid-training (``model`` and ``ema`` both set, ``model``
      holding different raw weights, a pickled criterion with a ``torch.device``).
    """
    with fake_ultralytics() as classes:
        ema = _as_upstream(model, classes)
        opt = {"state": {0: {"momentum_buffer": torch.zeros(16, 3, 3, 3, dtype=torch.float16)}},
               "param_groups": [{"lr": np.float64(0.0097), "momentum": 0.937, "weight_decay": 0.0005,
                                 "initial_lr": np.float64(0.01), "params": [0]}]}
        ck = {"date": "2026-01-01T00:00:00", "version": "8.4.190", "license": "AGPL-3.0", "docs": "https://x",
              "epoch": 2, "best_fitness": np.float64(0.125), "model": None, "ema": ema, "updates": 30,
              "optimizer": opt, "train_args": {"imgsz": 640, "epochs": 3, "data": "crack.yaml"},
              "train_metrics": {"metrics/mAP50(B)": 0.1}, "train_results": {"epoch": [1, 2]},
              "stopper": {"best_fitness": 0.1, "best_epoch": 1}, "modelopt": None, "scaler": None,
              "git": {"root": None, "branch": None}}
        if kind == "final84":
            ck.update(model=ema, ema=None, optimizer=None, updates=None, epoch=-1, best_fitness=None)
        elif kind == "mid80":
            raw = copy.deepcopy(model)
            with torch.no_grad():
                for p in raw.parameters():
                    p.add_(1.0)  # the raw (non-EMA) weights differ, so a loader using them would fail the check
            ck["model"] = _as_upstream(raw, classes)
            crit = classes["v8DetectionLoss"]()
            crit.bce = nn.BCEWithLogitsLoss(reduction="none")
            crit.device = torch.device("cpu")
            crit.assigner = classes["TaskAlignedAssigner"]()
            crit.assigner.topk = 10
            crit.bbox_loss = classes["BboxLoss"]()
            ema.criterion = crit
            for k in ("stopper", "modelopt", "scaler", "git", "license", "docs"):
                ck.pop(k)
        elif kind != "mid84":
            raise ValueError(kind)
        buf = io.BytesIO()
        torch.save(ck, buf, pickle_protocol=2)
    data = buf.getvalue()
    if prefix != "archive":
        data = rename_prefix(data, prefix)
    path.write_bytes(data)
    return path


def rename_prefix(data: bytes, prefix: str) -> bytes:
    """Rewrite a torch zip so its members live under ``prefix/`` instead of ``archive/``."""
    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            head, _, rest = info.filename.partition("/")
            dst.writestr(f"{prefix}/{rest}", src.read(info))
    return out.getvalue()


def zip_with_pickle(path: Path, pickle_bytes: bytes, prefix: str = "archive") -> Path:
    """A torch-style zip whose ``data.pkl`` is the given raw bytes (for hostile pickles)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr(f"{prefix}/data.pkl", pickle_bytes)
        z.writestr(f"{prefix}/byteorder", "little")
        z.writestr(f"{prefix}/version", "3\n")
    return path
