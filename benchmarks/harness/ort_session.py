"""The ``ort_session`` rows of ``crackess bench speed``: the exported graph's first calls with
ONNX Runtime's memory pattern on (its default) and off (:class:`crackess.export.OrtPipeline`'s).

The pattern is planned from one call's tensor sizes and laid out on the next call with the same
sizes (the graph's tile batch, and so its sizes, depends on where the boxes are). On an
inspection-sized frame that second call was several times slower than the rest and raised peak
memory. That shows in the first calls and in peak memory, which steady-state timings after
warm-up never see, and peak memory only in a process of its own: each side runs in fresh
subprocesses, taken in turns (on, off, on, ...), on the same saved frame.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from typing import Any, TypeVar

import numpy as np

from .common import PEAK_SOURCE, child_env

_CHILD = PEAK_SOURCE + r"""
import json, sys, time
import numpy as np
from crackess.export.ort import OrtPipeline
path, frame_path, pattern, threads, calls = (sys.argv[1], sys.argv[2], sys.argv[3] == "1", int(sys.argv[4]),
                                             int(sys.argv[5]))
frame = np.load(frame_path)
rss0 = peak_mib()
t = time.perf_counter()
pipe = OrtPipeline(path, threads=threads, mem_pattern=pattern)
session_s = time.perf_counter() - t
times = []
for _ in range(calls):
    t = time.perf_counter()
    pipe.run_raw(frame)
    times.append(time.perf_counter() - t)
peak = peak_mib()
print(json.dumps({"session_s": session_s, "calls_s": times, "peak_mib": peak, "peak_over_start_mib": peak - rss0}))
"""


_WORKER = PEAK_SOURCE + r"""
import sys, time
import numpy as np
from crackess.export.ort import OrtPipeline
path, frame_path, threads, out_path = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
providers = sys.argv[5].split(",") if len(sys.argv) > 5 else None
frame = np.load(frame_path)
pipe = OrtPipeline(path, threads=threads, providers=providers)
print("ready", flush=True)
for line in sys.stdin:
    cmd = line.strip()
    if cmd == "run":
        t = time.perf_counter()
        pipe(frame)
        print(time.perf_counter() - t, flush=True)
    elif cmd == "peak":
        print(peak_mib(), flush=True)
    elif cmd == "keep":
        r = pipe(frame)
        np.savez(out_path, mask=r.mask, boxes=r.boxes)
        print("kept", flush=True)
    else:
        break
"""


_PART_WORKER = r"""
import sys, time
import numpy as np
import onnxruntime as ort
path, inputs_path, threads, turn, out_path = (sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]),
                                              sys.argv[5])
providers = sys.argv[6].split(",") if len(sys.argv) > 6 else ["CPUExecutionProvider"]
opts = ort.SessionOptions()
opts.intra_op_num_threads = threads
opts.enable_mem_pattern = False
opts.log_severity_level = 3
session = ort.InferenceSession(path, opts, providers=providers)
with np.load(inputs_path) as z:
    arrays = [z[f"in{i}"] for i in range(len(z.files))]
names = [i.name for i in session.get_inputs()]
n = len(arrays[0])
def call():
    return [session.run(None, dict(zip(names, (a[i:i + turn] for a in arrays))))[0] for i in range(0, n, turn)]
print("ready", flush=True)
for line in sys.stdin:
    cmd = line.strip()
    if cmd == "run":
        t = time.perf_counter()
        call()
        print(time.perf_counter() - t, flush=True)
    elif cmd == "keep":
        np.save(out_path, np.concatenate(call(), 0))
        print("kept", flush=True)
    else:
        break
"""


_W = TypeVar("_W", bound="_Worker")


class _Worker:
    """A script in a process of its own that answers one line per command on a pipe; the files it
    reads and writes live in a temporary folder that :meth:`close` removes. Subclasses make the
    folder (:meth:`_folder`), write their inputs there, then :meth:`_start` the script."""

    def _folder(self) -> str:
        self.folder = tempfile.mkdtemp(prefix="crackess-ort-worker-")
        self.err_path = os.path.join(self.folder, "stderr.txt")
        return self.folder

    def _start(self, script: str, args: list[str]) -> None:
        # stderr to a file: a pipe nobody reads would stall the worker once onnxruntime's warnings fill it
        with open(self.err_path, "w") as err:
            self.proc = subprocess.Popen([sys.executable, "-c", script, *args], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, stderr=err, text=True, env=child_env())
        try:
            self._expect("ready")
        except RuntimeError:
            self.close()
            raise

    def _line(self) -> str:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait()
            with open(self.err_path) as f:
                err = f.read()
            raise RuntimeError(f"ORT worker stopped: {err.strip().splitlines()[-1:]}")
        return line.strip()

    def _expect(self, word: str) -> None:
        got = self._line()
        if got != word:
            raise RuntimeError(f"ORT worker said {got!r}, expected {word!r}")

    def _send(self, cmd: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()

    def call(self) -> float:
        """One call; its seconds, timed in the worker (no pipe time)."""
        self._send("run")
        return float(self._line())

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self._send("quit")
                self.proc.wait(timeout=30)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        shutil.rmtree(self.folder, ignore_errors=True)

    def __enter__(self: _W) -> _W:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class OrtWorker(_Worker):
    """An :class:`~crackess.export.ort.OrtPipeline` on one frame in a process of its own, called
    one frame at a time, so its calls can take turns with eager PyTorch calls in this process.

    Turns make a slow spell of a shared host hit both sides alike (the same eager call read
    2.3-4.2 s within minutes here); a separate process keeps the session from slowing the eager
    calls (a live session in the same process once made them up to 2x slower) and the eager
    side's memory out of the session's. The worker waits on a pipe between calls.
    """

    def __init__(self, graph: str | os.PathLike, frame: np.ndarray, threads: int, providers: list[str] | None = None):
        folder = self._folder()
        frame_path, self.out_path = os.path.join(folder, "frame.npy"), os.path.join(folder, "result.npz")
        np.save(frame_path, np.ascontiguousarray(frame))
        self._start(_WORKER, [os.fspath(graph), frame_path, str(threads), self.out_path,
                              *([",".join(providers)] if providers else [])])

    def peak_mib(self) -> float:
        """The worker's peak resident memory so far (MiB): the session and its calls, nothing else."""
        self._send("peak")
        return float(self._line())

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """``(mask (H, W) bool, boxes (N, 4))`` of one more call."""
        self._send("keep")
        self._expect("kept")
        with np.load(self.out_path) as z:
            return z["mask"], z["boxes"]


class PartWorker(_Worker):
    """One exported part (a plain ONNX graph with batched inputs ``in0``, ``in1``, ...) in a process
    of its own: each call runs the saved inputs ``turn`` rows a session run, as the pipeline
    graph's tile ``Loop`` does, and :meth:`result` returns the first output of every row."""

    def __init__(self, graph: str | os.PathLike, inputs: list[np.ndarray], threads: int, turn: int,
                 providers: list[str] | None = None):
        if not inputs or turn < 1:
            raise ValueError(f"a part needs inputs and turn >= 1, got {len(inputs)} inputs, turn {turn}")
        folder = self._folder()
        inputs_path, self.out_path = os.path.join(folder, "inputs.npz"), os.path.join(folder, "result.npy")
        arrays: dict[str, Any] = {f"in{i}": np.ascontiguousarray(a) for i, a in enumerate(inputs)}
        np.savez(inputs_path, **arrays)
        self._start(_PART_WORKER, [os.fspath(graph), inputs_path, str(threads), str(turn), self.out_path,
                                   *([",".join(providers)] if providers else [])])

    def result(self) -> np.ndarray:
        """The first output of one more call, all rows."""
        self._send("keep")
        self._expect("kept")
        return np.load(self.out_path)


def run(graph: str | os.PathLike, frame: np.ndarray, threads: int, pairs: int = 1, calls: int = 5) -> dict[str, Any]:
    """``{"on": {...}, "off": {...}, ...}``: per side the seconds of each of the first ``calls``
    calls (the fastest pair's, by total), the session's load seconds and peak resident memory;
    ``second_call_on_over_off`` and ``peak_on_over_off`` compare them."""
    folder = os.path.dirname(os.path.abspath(graph))
    frame_path = os.path.join(folder, "ort_session_frame.npy")
    np.save(frame_path, np.ascontiguousarray(frame))
    env = child_env()
    rows: dict[str, list[dict]] = {"on": [], "off": []}
    try:
        for _ in range(pairs):
            for side in ("on", "off"):
                args = [sys.executable, "-c", _CHILD, os.fspath(graph), frame_path, "1" if side == "on" else "0",
                        str(threads), str(calls)]
                out = subprocess.run(args, capture_output=True, text=True, env=env)
                if out.returncode != 0:
                    raise RuntimeError(f"ort_session probe failed: {out.stderr.strip().splitlines()[-1:]}")
                rows[side].append(json.loads(out.stdout.strip().splitlines()[-1]))
    finally:
        os.unlink(frame_path)
    best = {s: min(v, key=lambda r: sum(r["calls_s"])) for s, v in rows.items()}
    rep: dict[str, Any] = {"frame_hw": list(frame.shape[:2]), "pairs": pairs, "calls": calls, **best}
    if calls >= 2:
        rep["second_call_on_over_off"] = best["on"]["calls_s"][1] / best["off"]["calls_s"][1]
    rep["last_call_on_over_off"] = best["on"]["calls_s"][-1] / best["off"]["calls_s"][-1]
    rep["peak_on_over_off"] = best["on"]["peak_mib"] / best["off"]["peak_mib"]
    return rep


__all__ = ["OrtWorker", "PartWorker", "run"]
