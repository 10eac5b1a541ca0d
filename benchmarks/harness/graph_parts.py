"""The ``graph_parts`` rows of ``crackess bench speed``: the parts of the pipeline that take most of a
frame's time, each exported alone and run by ONNX Runtime against the same module in eager PyTorch.

The graph / eager ratio of a whole frame mixes two things: what the graph saves (Python, the
eager code's small ops, fused activations) and how fast each runtime's kernels run the same
convolutions on this CPU. These rows measure the second alone, part by part, on the batch a
real frame gives (a 1920 x 1080 survey frame and the tiles its boxes touch):

* ``detector``: the sliced detector on the frame's slice batch ``(N, 3, d, d)``;
* ``encoder``: the segmenter's image encoder, with the early features the head reads, on the
  picked tiles ``(n, 3, S, S)``;
* ``decoder``: prompt encoder and mask decoder, one box a tile;
* ``head``: the high-resolution mask head on the same tiles.

Each side runs a part as the pipeline runs it: eager with channels-last inputs under
``inference_mode``, the head a few tiles a call as :meth:`PipelineCore._head` does on a CPU; the
ONNX side the tiles a few a turn as the graph's tile ``Loop`` does (the detector's batch is
outside that loop, in one call). The inputs are random (seeded): none of these parts does
data-dependent work. The ONNX side runs in a worker process of its own, taking turns with the
eager calls (:class:`.ort_session.PartWorker`), and both sides' outputs are compared.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time

import numpy as np
import torch
from torch import nn

from crackess.export.graphs import export_onnx
from crackess.export.pipeline_graph import TILE_CHUNK
from crackess.pipeline.core import PipelineCore
from crackess.segment import EdgeSAM
from crackess.segment.image_encoder import RepViTImageEncoder

from .common import Timing, synchronize
from .ort_session import PartWorker
from .system import active_tiles, make_pipeline


class _Encoder(nn.Module):
    def __init__(self, encoder: RepViTImageEncoder):
        super().__init__()
        self.encoder = encoder

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encoder.forward_with_early(x)


class _Decoder(nn.Module):
    def __init__(self, segmenter: EdgeSAM):
        super().__init__()
        self.segmenter = segmenter

    def forward(self, emb: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        return self.segmenter.decode(emb, boxes=boxes, multimask_output=False)[0]


def part_inputs(pipe, slices: int, tiles: int, seed: int = 0) -> dict[str, tuple[torch.Tensor, ...]]:
    """Random inputs of each part's shapes (NCHW-contiguous; eager calls get channels-last copies)."""
    g = torch.Generator().manual_seed(seed)
    core = pipe.core
    s, d = core.segmenter.img_size, core.det_imgsz
    jitter = torch.rand(tiles, 4, generator=g) * (s / 8)
    boxes = torch.tensor([s / 4, s / 4, 3 * s / 4, 3 * s / 4]) + jitter * torch.tensor([-1.0, -1.0, 1.0, 1.0])
    out = {"detector": (torch.rand(slices, 3, d, d, generator=g),),
           "encoder": (torch.randn(tiles, 3, s, s, generator=g),),
           "decoder": (torch.randn(tiles, 256, s // 16, s // 16, generator=g), boxes)}
    if core.hr_head is not None:
        out["head"] = (torch.randn(tiles, 3, s, s, generator=g), torch.randn(tiles, 48, s // 4, s // 4, generator=g),
                       torch.randn(tiles, 1, s // 4, s // 4, generator=g))
    return out


def part_modules(pipe) -> dict[str, nn.Module]:
    core = pipe.core
    mods: dict[str, nn.Module] = {"detector": core.detector, "encoder": _Encoder(core.segmenter.image_encoder),
                                  "decoder": _Decoder(core.segmenter)}
    if core.hr_head is not None:
        mods["head"] = core.hr_head
    return {k: m.eval() for k, m in mods.items()}


def _eager_call(name: str, module: nn.Module, args: tuple[torch.Tensor, ...], dev: torch.device):
    """``fn() -> first output``: the part as the eager pipeline calls it on ``dev``."""
    xs = tuple(a.to(dev).contiguous(memory_format=torch.channels_last) if a.dim() == 4 else a.to(dev) for a in args)
    step = PipelineCore.HEAD_CHUNK_CPU if name == "head" and dev.type == "cpu" else len(xs[0])

    @torch.inference_mode()
    def fn() -> torch.Tensor:
        outs = [module(*(a[i:i + step] for a in xs)) for i in range(0, len(xs[0]), step)]
        firsts = [o[0] if isinstance(o, tuple) else o for o in outs]
        return torch.cat(firsts, 0)

    return fn


def _timed(fn, dev: torch.device) -> float:
    synchronize(dev)
    t = time.perf_counter()
    fn()
    synchronize(dev)
    return time.perf_counter() - t


def compare(cpu_modules: dict[str, nn.Module], modules: dict[str, nn.Module], inputs: dict[str, tuple[torch.Tensor, ...]],
            turns: dict[str, int], repeats: int, warmup: int, threads: int, dev: torch.device,
            providers: list[str] | None = None) -> dict[str, dict]:
    """Each part of ``inputs``: ``cpu_modules[name]`` exported, run by ONNX Runtime ``turns[name]``
    rows a session run in a worker, against ``modules[name]`` eager on ``dev``, taking turns."""
    folder = tempfile.mkdtemp(prefix="crackess-parts-")
    parts: dict[str, dict] = {}
    try:
        for name, args in inputs.items():
            path = os.path.join(folder, f"{name}.onnx")
            names = [f"in{i}" for i in range(len(args))]
            with torch.no_grad():
                export_onnx(cpu_modules[name], args, path, names, ["out"],
                            dynamic_axes={n: {0: "batch"} for n in names})
            eager = _eager_call(name, modules[name], args, dev)
            turn = min(turns[name], len(args[0]))
            with PartWorker(path, [a.numpy() for a in args], threads, turn, providers) as worker:
                for _ in range(warmup):
                    eager()
                    worker.call()
                samples: dict[str, list[float]] = {"eager": [], "ort": []}
                for r in range(repeats):
                    for side in (("eager", "ort") if r % 2 == 0 else ("ort", "eager")):
                        samples[side].append(_timed(eager, dev) if side == "eager" else worker.call())
                got = worker.result()
            want = eager().float().cpu().numpy()
            e, o = Timing(samples["eager"], warmup), Timing(samples["ort"], warmup)
            parts[name] = {"batch": int(len(args[0])), "ort_turn": int(turn), "eager": e.to_dict(), "ort": o.to_dict(),
                           "eager_over_ort": e.median / o.median, "max_abs_diff": float(np.abs(got - want).max()),
                           "max_abs_output": float(np.abs(want).max())}
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return parts


def run(models, frame: np.ndarray, repeats: int, warmup: int, threads: int, dev: torch.device | None = None,
        providers: list[str] | None = None, chunk: int = TILE_CHUNK) -> dict:
    """``{"parts": {name: {...}}, ...}`` on the batches ``frame`` gives: its detector slices and the
    tiles its boxes (found by the eager pipeline at 0 points) touch. Per part the batch, both sides'
    :class:`Timing`, their ratio (eager seconds over ONNX Runtime seconds: above 1, ONNX Runtime runs
    the part faster) and the largest difference between their outputs; ``eager_over_ort`` of the
    parts together."""
    dev = torch.device("cpu") if dev is None else dev
    cpu_pipe = make_pipeline(models, 0, initial_mask=False)
    hw = frame.shape[:2]
    tiles = max(1, active_tiles(cpu_pipe, cpu_pipe(frame).boxes, hw))
    slices = len(cpu_pipe.core.det_tile_grid(hw)) if cpu_pipe.core.det_tile > 0 else 1
    pipe = cpu_pipe if dev.type == "cpu" else make_pipeline(models, 0, initial_mask=False, device=dev)
    inputs = part_inputs(cpu_pipe, slices, tiles)
    # the detector's batch is outside the graph's tile loop: one call
    turns = {name: (slices if name == "detector" else chunk) for name in inputs}
    parts = compare(part_modules(cpu_pipe), part_modules(pipe), inputs, turns, repeats, warmup, threads, dev, providers)
    total_e = sum(p["eager"]["median_s"] for p in parts.values())
    total_o = sum(p["ort"]["median_s"] for p in parts.values())
    return {"frame_hw": [int(hw[0]), int(hw[1])], "tiles": tiles, "slices": slices, "tile_chunk": chunk,
            "eager_device": str(dev), "ort_providers": providers or ["CPUExecutionProvider"],
            "head_chunk_eager": PipelineCore.HEAD_CHUNK_CPU,
            "protocol": "alternating, ONNX Runtime in a worker process, random inputs of a real frame's batch",
            "parts": parts, "eager_s": total_e, "ort_s": total_o, "eager_over_ort": total_e / total_o}


__all__ = ["compare", "part_inputs", "part_modules", "run"]
