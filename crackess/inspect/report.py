"""One static HTML report per inspection run: a page a bridge engineer opens from a USB stick.

``write_report(INSPECTION_DIR)`` reads what ``crackess inspect`` wrote (``manifest.jsonl``, the
per-frame ``results/*.json`` and masks, ``run.json`` when present) and writes:

* ``report.html``: the summary, a histogram of crack widths (inline SVG), and a sortable table
  with one row per frame. The table's data sits in one JSON block; the page builds the rows.
* ``report_files/thumbs/<i>.jpg``: a small overlay per frame, loaded lazily as rows scroll in.
* ``report_files/views/<i>.jpg`` and ``report_files/frames/<i>.js``: the frame view (the frame,
  with each crack's outline as an SVG path that can be switched on and off, and its
  measurements), loaded only when the frame is opened. They are script files, not JSON fetched
  with ``fetch``: browsers block ``fetch`` on ``file://`` pages, and the report needs no server,
  no internet and no CDN.

Everything from the run placed in the page (file names, error messages) goes through JSON with
``<``, ``>`` and ``&`` escaped, and the page sets it with ``textContent``: a file name holding
``<script>`` stays text. The URL hash drives the view (``#sort=max_width:desc&frame=3``), so a
link can open the page sorted, on one frame.
"""

from __future__ import annotations

import html
import json
import os
import string
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from .._files import atomic_write_bytes, ensure_writable_dir
from .._version import __version__
from ..data.io import read_image, read_mask
from ..errors import CrackessError, DataError, OutputError
from .folder import RUN_FILE, _stem_for, key_path, printable, read_manifest

FILES_DIR = "report_files"
MAX_CONTOUR_POINTS = 400     # per crack outline: keeps a frame file small at any image size


@dataclass
class ReportInfo:
    """What :func:`write_report` wrote: the page, its size in bytes, and the frame counts."""

    path: Path
    html_bytes: int
    frames: int
    with_cracks: int
    errors: int
    seconds: float


def _safe_json(obj: Any) -> str:
    """JSON that can sit inside ``<script>``: no ``</script>``, no ``<!--`` can close or open anything."""
    text = printable(json.dumps(obj, allow_nan=False, separators=(",", ":"), ensure_ascii=False))
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _fmt(v: float | None, unit: str) -> str:
    return "–" if v is None else f"{v:.1f} {unit}" if v >= 10 else f"{v:.2f} {unit}"


def _resize(img: np.ndarray, width: int) -> np.ndarray:
    h, w = img.shape[:2]
    if w <= width:
        return img
    return cv2.resize(img, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


def _write_jpeg(path: Path, rgb: np.ndarray, quality: int = 80) -> None:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise OutputError(f"cannot encode {path.name}")
    atomic_write_bytes(path, buf.tobytes())


def _outlines(mask: np.ndarray, cracks: list[dict], scale: float) -> list[str]:
    """One SVG path (view pixels) per crack: every boundary of its pixels inside its box, outer
    ones and those of holes (intact concrete a crack network encloses), drawn with the even-odd
    fill rule so that a hole stays a hole."""
    paths = []
    for c in cracks:
        x0, y0, x1, y1 = (int(round(v)) for v in c["bbox_xyxy"])
        sub = np.ascontiguousarray(mask[y0:y1, x0:x1]).astype(np.uint8)
        # two levels (outer boundaries and hole boundaries); the page fills the path even-odd
        contours, _ = cv2.findContours(sub, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        parts = []
        budget = MAX_CONTOUR_POINTS
        for cnt in sorted(contours, key=cv2.contourArea, reverse=True):
            if budget <= 0:
                break
            eps = 0.5
            while len(cnt) > budget and eps < 64:
                cnt = cv2.approxPolyDP(cnt, eps, True)
                eps *= 2
            pts = cnt.reshape(-1, 2)
            budget -= len(pts)
            parts.append("M" + "L".join(f"{(x + x0) * scale:.1f},{(y + y0) * scale:.1f}" for x, y in pts) + "Z")
        paths.append("".join(parts))
    return paths


def _measure(c: dict, key: str, unit: str) -> float | None:
    """A crack's ``key`` (``length``, ``max_width``, ``mean_width``) in the report's one ``unit``."""
    v = c.get(f"{key}_{unit}")
    return float(v) if v is not None else None


def _result_json(root: Path, row: dict) -> Path:
    """A manifest row's result JSON (rows of older versions name no file: the default name)."""
    return root / str(row.get("json") or f"results/{_stem_for(str(row.get('image', '')))}.json")


def _report_unit(root: Path, rows: list[dict]) -> tuple[str, str]:
    """The one unit of the whole report and a note: ``mm`` only when every finished frame was
    measured with a scale, else ``px`` (every result has pixels), so no figure mixes the two."""
    scales = set()
    for row in rows:
        if row.get("status") != "ok":
            continue
        if "mm_per_px" in row:
            scales.add(row["mm_per_px"])
            continue
        try:
            res = json.loads(_result_json(root, row).read_text(encoding="utf-8"))
            scales.add(res.get("mm_per_px"))
        except (OSError, ValueError):
            continue
    if scales and None not in scales:
        note = "" if len(scales) == 1 else f" (frames measured at {len(scales)} scales)"
        return "mm", "lengths and widths in mm" + note
    if scales - {None}:
        return "px", "lengths and widths in px: some frames were measured without a mm scale"
    return "px", "lengths and widths in px"


def _histogram_svg(widths: list[float], unit: str, bins: int = 20) -> str:
    if not widths:
        return '<p class="muted">No cracks were found, so there is no width histogram.</p>'
    hist, edges = np.histogram(np.asarray(widths, float), bins=bins)
    top = max(int(hist.max()), 1)
    w, h, pad = 640, 200, 30
    bw = (w - 2 * pad) / bins
    bars = []
    for i, n in enumerate(hist):
        bh = (h - 2 * pad) * n / top
        x, y = pad + i * bw, h - pad - bh
        bars.append(f'<rect x="{x:.1f}" y="{y:.1f}" width="{bw - 2:.1f}" height="{bh:.1f}">'
                    f'<title>{edges[i]:.2f}–{edges[i + 1]:.2f} {unit}: {int(n)} crack(s)</title></rect>')
    labels = (f'<text x="{pad}" y="{h - 8}">{edges[0]:.2f}</text>'
              f'<text x="{w - pad}" y="{h - 8}" text-anchor="end">{edges[-1]:.2f} {html.escape(unit)}</text>'
              f'<text x="{pad}" y="{pad - 10}">{top} crack(s)</text>')
    return (f'<svg class="hist" viewBox="0 0 {w} {h}" role="img" aria-label="crack width histogram">'
            f'{"".join(bars)}<line x1="{pad}" y1="{h - pad}" x2="{w - pad}" y2="{h - pad}"/>{labels}</svg>')


def _frame_script(i: int, payload: dict) -> str:
    return f"window.crackessFrame({i}, JSON.parse({json.dumps(_safe_json(payload))}));\n"


def write_report(inspection_dir: str | os.PathLike, out: str | os.PathLike | None = None, *,
                 thumb_px: int = 240, view_px: int = 1280, progress: bool = True) -> ReportInfo:
    """Write the HTML report of an inspection folder; see the module docstring.

    Args:
        inspection_dir: the ``--out`` folder of ``crackess inspect`` (holds ``manifest.jsonl``).
        out: the page; default ``INSPECTION_DIR/report.html``. Its images go in
            ``report_files/`` beside it, so the page and that folder travel together.
        thumb_px, view_px: widths of the table thumbnails and of the frame view, in pixels.

    Returns:
        :class:`ReportInfo` with the page's path and size.
    """
    t0 = time.perf_counter()
    root = Path(inspection_dir)
    manifest = root / "manifest.jsonl"
    if not manifest.is_file():
        raise DataError(f"{root} holds no manifest.jsonl: give the --out folder of a crackess inspect run")
    for name, v, lo in (("thumb_px", thumb_px, 32), ("view_px", view_px, 128)):
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= 8192:
            raise DataError(f"{name} must be an integer in [{lo}, 8192], got {v!r}")
    page = Path(out) if out is not None else root / "report.html"
    if page.suffix.lower() not in (".html", ".htm"):
        raise OutputError(f"the report must end in .html, got {page.name!r}")
    ensure_writable_dir(page.parent if str(page.parent) else Path("."))
    files = page.parent / FILES_DIR
    for sub in ("thumbs", "views", "frames"):
        ensure_writable_dir(files / sub)
    run: dict = {}
    if (root / RUN_FILE).is_file():
        try:
            run = json.loads((root / RUN_FILE).read_text(encoding="utf-8"))
        except ValueError:
            run = {}
    # run.json writes the folder escaped like the image keys (bytes that are not UTF-8 as %XX)
    folder = run.get("folder")
    source = (key_path(folder[1:], Path("/")) if folder.startswith("/") else Path(folder)) \
        if isinstance(folder, str) else None
    rows = sorted(read_manifest(manifest).values(), key=lambda r: str(r.get("image", "")))
    table: list[dict] = []
    widths: list[float] = []
    unit, unit_note = _report_unit(root, rows)
    total_len = {"px": 0.0, "mm": 0.0}
    widest: tuple[float, str, str] | None = None
    for i, row in enumerate(tqdm(rows, desc="report", disable=not progress, dynamic_ncols=True)):
        key = str(row.get("image", ""))
        error = str(row.get("error", ""))
        if source is not None:
            error = error.replace(str(source) + os.sep, "")      # frame names relative to the run's folder
        entry: dict[str, Any] = {"i": i, "image": key, "status": row.get("status", "error"),
                                 "cracks": 0, "longest": None, "max_width": None, "unit": unit, "error": error}
        if entry["status"] == "ok":
            try:
                entry.update(_one_frame(root, files, i, key, row, source, thumb_px, view_px, unit))
            except (CrackessError, OSError, ValueError, KeyError) as exc:
                entry.update(status="error", error=f"report: {type(exc).__name__}: {exc}")
        if entry["status"] == "ok":
            widths += entry.pop("widths")
            total_len[unit] += entry.pop("total_length")
            if entry["max_width"] is not None and (widest is None or entry["max_width"] > widest[0]):
                widest = (entry["max_width"], unit, key)
        table.append(entry)
    ok = [e for e in table if e["status"] == "ok"]
    with_cracks = sum(1 for e in ok if e["cracks"] > 0)
    errors = len(table) - len(ok)
    settings = run.get("settings") if isinstance(run.get("settings"), dict) else {}
    weights = run.get("weights") if isinstance(run.get("weights"), dict) else {}
    summary = [("frames inspected", str(len(table))), ("frames with cracks", str(with_cracks)),
               ("errors", str(errors)), ("total crack length", _fmt(total_len[unit], unit)),
               ("widest crack", "–" if widest is None else f"{_fmt(widest[0], widest[1])} ({widest[2]})"),
               ("unit", unit_note)]
    summary_html = "".join(f"<div class=\"card\"><div class=\"v\">{html.escape(v)}</div>"
                           f"<div class=\"k\">{html.escape(k)}</div></div>" for k, v in summary)
    details = {"settings": settings, "weights": weights, "crackess": run.get("crackess", __version__),
               "made": time.strftime("%Y-%m-%d %H:%M"), "source": str(source) if source else None}
    template = string.Template(resources.files("crackess.inspect").joinpath("report_template.html")
                               .read_text(encoding="utf-8"))
    text = template.substitute(
        title=html.escape(printable(f"crackess inspection: {root.resolve().name}")),
        summary=summary_html,
        histogram=_histogram_svg(widths, unit),
        width_unit=html.escape(unit),
        data=_safe_json({"rows": table, "details": details, "files": FILES_DIR}),
    )
    data = text.encode("utf-8")
    atomic_write_bytes(page, data)
    return ReportInfo(page, len(data), len(table), with_cracks, errors, time.perf_counter() - t0)


def _one_frame(root: Path, files: Path, i: int, key: str, row: dict, source: Path | None,
               thumb_px: int, view_px: int, unit: str) -> dict:
    stem = _stem_for(key)
    result = json.loads(_result_json(root, row).read_text(encoding="utf-8"))
    cracks = list(result.get("cracks") or [])
    mask_rel = str(row.get("mask") or f"results/{stem}_mask.png")
    mask = read_mask(root / mask_rel)
    overlay_path = root / (mask_rel[: -len("_mask.png")] + "_overlay.png" if mask_rel.endswith("_mask.png")
                           else f"results/{stem}_overlay.png")
    frame_path = key_path(key, source) if source is not None else None
    overlay = read_image(overlay_path)
    base = read_image(frame_path) if frame_path is not None and frame_path.is_file() else overlay
    if base.shape[:2] != mask.shape:
        base = cv2.resize(base, (mask.shape[1], mask.shape[0]), interpolation=cv2.INTER_AREA)
    _write_jpeg(files / "thumbs" / f"{i}.jpg", _resize(overlay, thumb_px), 75)
    view = _resize(base, view_px)
    _write_jpeg(files / "views" / f"{i}.jpg", view, 85)
    scale = view.shape[1] / mask.shape[1]
    outlines = _outlines(mask, cracks, scale)
    measured: list[dict[str, Any]] = []
    lengths: list[float] = []
    widths: list[float] = []
    for n, (c, path) in enumerate(zip(cracks, outlines)):
        length = _measure(c, "length", unit)
        width = _measure(c, "max_width", unit)
        mean = _measure(c, "mean_width", unit)
        lengths.append(round(length or 0.0, 2))
        widths.append(round(width or 0.0, 3))
        measured.append({"n": n + 1, "path": path, "length": lengths[-1], "max_width": widths[-1],
                         "mean_width": round(mean or 0.0, 3), "unit": unit,
                         "orientation": round(float(c.get("orientation_deg") or 0.0), 1)})
    payload = {"image": key, "w": int(view.shape[1]), "h": int(view.shape[0]), "cracks": measured}
    atomic_write_bytes(files / "frames" / f"{i}.js", _frame_script(i, payload).encode("utf-8"))
    return {"cracks": len(cracks), "longest": max(lengths) if lengths else None,
            "max_width": max(widths) if widths else None, "unit": unit, "widths": widths,
            "total_length": float(sum(lengths)) if lengths else 0.0}


__all__ = ["write_report", "ReportInfo", "RUN_FILE", "FILES_DIR"]
