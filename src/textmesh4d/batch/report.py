"""``textmesh4d report DIR``: a page to look at a batch (or one run), and its numbers as CSV.

``DIR/report.html`` opens from disk, with no server and no network: its styles, the
sorting script and the loss-curve plots (inline SVG) are in the page; the animated preview
(the run's GIF, else its MP4) and the contact sheet are referred to by relative paths inside
DIR, so the page works wherever DIR is copied as a whole (a copy of the page alone shows
no images). At the top, a summary table with one row per job, sorted by any column with a
click on its heading (again: the other direction; empty cells stay last); below, one entry
per job: prompt, status or error, preview, contact sheet, metrics (the CLIP score, or the
reason there is none; flipped-face fraction, edge-length distortion, jitter, volume ratio:
means over the frames) and its loss curves. ``DIR/report.csv`` holds the summary table's
numbers. Both are written atomically.

DIR is a batch directory (its ``manifest.jsonl``; what each run measured is read again from
its ``metrics.json``) or one run directory (``metrics.json`` / ``config.json``).
"""

from __future__ import annotations

import csv
import html
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from textmesh4d.batch.jobs import run_state
from textmesh4d.batch.manifest import (
    GEOMETRY_KEYS,
    ManifestEntry,
    manifest_path,
    read_manifest,
    read_metrics,
    summarize_run,
)
from textmesh4d.config import param, validate
from textmesh4d.errors import ConfigError
from textmesh4d.fileio import write_text

REPORT_HTML = "report.html"
"""File name of the page inside DIR."""
REPORT_CSV = "report.csv"
"""File name of the table inside DIR."""
CSV_COLUMNS = (
    "job",
    "prompt",
    "seed",
    "kind",
    "status",
    "clip_score",
    *GEOMETRY_KEYS,
    "wall_time_seconds",
    "peak_rss_mib",
    "error",
)
"""Columns of report.csv, which are also the summary table's."""
_NUMERIC = {"seed", "clip_score", *GEOMETRY_KEYS, "wall_time_seconds", "peak_rss_mib"}


@dataclass
class ReportConfig:
    """What the report shows."""

    title: str = "textmesh4d report"
    """Heading of the page."""
    curves: tuple[str, ...] = ("static/neus/loss", "static/refine/loss", "dynamic/total")
    """Loss curves plotted per job (keys of metrics.json's loss_curves; missing ones skipped)."""
    plot_width: int = param(260, ge=80, le=2000)
    """Width of one loss-curve plot in pixels."""
    plot_height: int = param(90, ge=40, le=1000)
    """Height of one loss-curve plot in pixels."""
    max_points: int = param(300, ge=2)
    """Points per plotted curve at most (longer curves are subsampled, last point kept)."""


def collect_entries(directory: str | Path) -> list[ManifestEntry]:
    """The jobs of a batch directory, or the one run of a run directory, with current metrics."""
    directory = Path(directory)
    if manifest_path(directory).is_file():
        return [summarize_run(e, directory) for e in read_manifest(directory)]
    if (directory / "metrics.json").is_file() or (directory / "config.json").is_file():
        data = read_metrics(directory) or {}
        if not data:
            try:
                data = json.loads((directory / "config.json").read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError):
                data = {}
        state = run_state(directory)
        entry = ManifestEntry(
            job=directory.resolve().name,
            prompt=str(data.get("prompt", "")),
            seed=int(data.get("seed", 0)),
            status="done" if state == "done" else "pending",
            run_dir=".",
        )
        return [summarize_run(entry, directory)]
    raise ConfigError(f"{directory} is neither a batch directory nor a run directory")


def table_rows(entries: list[ManifestEntry]) -> list[dict[str, object]]:
    """One dict per job with the CSV columns (numbers as numbers, None where missing)."""
    rows = []
    for e in entries:
        rss = (e.peak_memory or {}).get("cpu_max_rss_bytes")
        row: dict[str, object] = {
            "job": e.job,
            "prompt": e.prompt,
            "seed": e.seed,
            "kind": e.kind,
            "status": e.status,
            "clip_score": e.clip_score,
            **{k: e.geometry.get(k) for k in GEOMETRY_KEYS},
            "wall_time_seconds": e.wall_time_seconds,
            "peak_rss_mib": None if rss is None else rss / 2**20,
            "error": e.error,
        }
        rows.append(row)
    return rows


def write_report(
    directory: str | Path, config: ReportConfig | None = None, *, files: set[str] | None = None
) -> tuple[Path, Path]:
    """Write ``DIR/report.html`` and ``DIR/report.csv``; returns their paths.

    ``files``: the files DIR holds, relative to it, when DIR is a local view of object storage
    that holds only the manifest and metrics (None: look at the disk).
    """
    config = config or ReportConfig()
    validate(config)
    directory = Path(directory)
    entries = collect_entries(directory)
    rows = table_rows(entries)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if v is None else v for k, v in row.items()})
    csv_path = write_text(directory / REPORT_CSV, buf.getvalue())
    page = render_page(entries, rows, directory, config, files=files)
    html_path = write_text(directory / REPORT_HTML, page)
    return html_path, csv_path


# --------------------------------------------------------------------------- the page
def _esc(value: object) -> str:
    return html.escape(str(value), quote=True)


def _url(rel: str) -> str:
    return "/".join(quote(part) for part in Path(rel).parts)


def _show(value: object) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _anchor(job: str) -> str:
    return "job-" + "".join(c if c.isalnum() or c in "-_" else "_" for c in job)


def render_page(
    entries: list[ManifestEntry],
    rows: list[dict],
    directory: Path,
    config: ReportConfig,
    *,
    files: set[str] | None = None,
) -> str:
    """The whole report.html (paths of images relative to ``directory``; ``files`` as in
    :func:`write_report`)."""
    counts = {
        s: sum(e.status == s for e in entries) for s in ("done", "failed", "running", "pending")
    }
    summary = ", ".join(f"{n} {s}" for s, n in counts.items() if n)
    head = "".join(
        f'<th data-type="{"number" if c in _NUMERIC else "text"}">{_esc(c)}</th>'
        for c in CSV_COLUMNS
    )
    body = []
    for e, row in zip(entries, rows):
        cells = []
        for c in CSV_COLUMNS:
            v = row[c]
            shown = _esc(_show(v))
            if c == "job":
                shown = f'<a href="#{_anchor(e.job)}">{shown}</a>'
            cells.append(f'<td data-value="{_esc("" if v is None else v)}">{shown}</td>')
        body.append(f'<tr data-job="{_esc(e.job)}">{"".join(cells)}</tr>')
    sections = "\n".join(_entry(e, directory, config, files) for e in entries)
    return _PAGE.format(
        title=_esc(config.title),
        summary=_esc(f"{len(entries)} jobs: {summary}" if entries else "no jobs"),
        head=head,
        rows="\n".join(body),
        entries=sections,
        style=_STYLE,
        script=_SCRIPT,
    )


def _entry(e: ManifestEntry, directory: Path, config: ReportConfig, files: set[str] | None) -> str:
    metrics = read_metrics(directory / e.run_dir) or {}
    parts = [f'<section class="entry" id="{_anchor(e.job)}" data-job="{_esc(e.job)}">']
    parts.append(f"<h2>{_esc(e.prompt)}</h2>")
    meta = f"{e.job} · seed {e.seed} · {e.kind} · {e.status}"
    parts.append(f'<p class="meta">{_esc(meta)}</p>')
    if e.error:
        parts.append(f'<p class="error">{_esc(e.error)}</p>')
    note = (metrics.get("priors") or {}).get("note")
    if note:
        parts.append(f'<p class="note">{_esc(note)}</p>')
    media = []
    exports = {
        k: v
        for k, v in e.exports.items()
        if ((directory / v).is_file() if files is None else Path(v).as_posix() in files)
    }
    if "gif" in exports:
        media.append(
            _figure(f'<img src="{_url(exports["gif"])}" alt="animated preview">', "preview")
        )
    elif "mp4" in exports:
        video = (
            f'<video src="{_url(exports["mp4"])}" controls loop muted autoplay playsinline></video>'
        )
        media.append(_figure(video, "preview"))
    if "png" in exports:
        media.append(
            _figure(f'<img src="{_url(exports["png"])}" alt="contact sheet">', "contact sheet")
        )
    if media:
        parts.append(f'<div class="media">{"".join(media)}</div>')
    links = [
        f'<a href="{_url(v)}">{_esc(k)}</a>'
        for k, v in exports.items()
        if k in ("glb", "usd", "mp4")
    ]
    if links:
        parts.append(f'<p class="files">files: {" ".join(links)}</p>')
    parts.append(_metrics_table(e))
    curves = metrics.get("loss_curves") or {}
    plots = [
        curve_svg(k, curves[k], config.plot_width, config.plot_height, config.max_points)
        for k in config.curves
        if k in curves
    ]
    plots = [p for p in plots if p]
    if plots:
        parts.append(f'<div class="curves">{"".join(plots)}</div>')
    parts.append("</section>")
    return "\n".join(parts)


def _figure(inner: str, caption: str) -> str:
    return f"<figure>{inner}<figcaption>{_esc(caption)}</figcaption></figure>"


def _metrics_table(e: ManifestEntry) -> str:
    clip = (
        _show(e.clip_score)
        if e.clip_score is not None
        else f"none: {e.clip_reason or 'not computed'}"
    )
    rss = (e.peak_memory or {}).get("cpu_max_rss_bytes")
    cuda = (e.peak_memory or {}).get("cuda_max_allocated_bytes")
    rows = [
        ("CLIP score", clip),
        ("flipped-face fraction", _show(e.geometry.get("flipped_fraction"))),
        ("edge-length distortion", _show(e.geometry.get("edge_distortion"))),
        ("jitter", _show(e.geometry.get("jitter"))),
        ("volume ratio", _show(e.geometry.get("volume_ratio"))),
        ("wall time (s)", _show(e.wall_time_seconds)),
        ("peak memory (MiB)", _show(None if rss is None else rss / 2**20)),
    ]
    if cuda is not None:
        rows.append(("peak CUDA memory (MiB)", _show(cuda / 2**20)))
    cells = "".join(f"<tr><th>{_esc(k)}</th><td>{_esc(v)}</td></tr>" for k, v in rows)
    return f'<table class="metrics">{cells}</table>'


def curve_svg(name: str, values: list, width: int, height: int, max_points: int) -> str:
    """A small inline SVG of one loss curve (index on x, value on y; NaN/None skipped)."""
    finite = [
        (i, float(v))
        for i, v in enumerate(values)
        if isinstance(v, (int, float)) and math.isfinite(v)
    ]
    if not finite:
        return ""
    stride = max(1, math.ceil(len(finite) / max_points))
    points = finite[::stride]
    if points[-1] != finite[-1]:
        points.append(finite[-1])
    lo, hi = min(v for _, v in finite), max(v for _, v in finite)
    span = (hi - lo) or 1.0
    last = max(len(values) - 1, 1)
    pad, top = 4.0, 16.0

    def xy(i: int, v: float) -> str:
        x = pad + (width - 2 * pad) * i / last
        y = top + (height - top - pad) * (hi - v) / span
        return f"{x:.1f},{y:.1f}"

    if len(points) == 1:
        cx, cy = xy(*points[0]).split(",")
        mark = f'<circle cx="{cx}" cy="{cy}" r="2.5"/>'
    else:
        mark = f'<polyline points="{" ".join(xy(i, v) for i, v in points)}"/>'
    label = f"{lo:.3g} … {hi:.3g}"
    return (
        f'<svg class="curve" xmlns="http://www.w3.org/2000/svg" width="{width}" '
        f'height="{height}" viewBox="0 0 {width} {height}" role="img" aria-label="{_esc(name)}">'
        f"<title>{_esc(name)}: {len(finite)} steps, {_esc(label)}</title>"
        f'<text x="{pad}" y="11">{_esc(name)}</text>'
        f'<text x="{width - pad}" y="11" text-anchor="end">{_esc(label)}</text>'
        f"{mark}</svg>"
    )


_STYLE = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 1.5em; color: #222; }
table { border-collapse: collapse; }
#summary th, #summary td { border: 1px solid #ccc; padding: 2px 6px; text-align: left; }
#summary th { cursor: pointer; background: #f0f0f0; user-select: none; }
#summary th[data-order="asc"]::after { content: " ▲"; }
#summary th[data-order="desc"]::after { content: " ▼"; }
.entry { border-top: 1px solid #bbb; margin-top: 1.5em; padding-top: .5em; }
.meta { color: #666; } .error { color: #b00020; } .note { color: #8a6d00; }
.media { display: flex; gap: 1em; flex-wrap: wrap; }
.media img, .media video { height: 200px; width: auto; image-rendering: pixelated; }
figure { margin: 0; } figcaption { color: #666; font-size: 12px; }
.metrics th { text-align: left; font-weight: normal; color: #555; padding-right: 1em;
  white-space: nowrap; }
.curves { display: flex; gap: .5em; flex-wrap: wrap; margin-top: .5em; }
.curve { border: 1px solid #ddd; background: #fafafa; }
.curve text { font-size: 10px; fill: #555; }
.curve polyline { fill: none; stroke: #3566a8; stroke-width: 1.5; }
.curve circle { fill: #3566a8; }
"""

# clicking a heading sorts the rows by that column; again: the other direction
_SCRIPT = """
const table = document.getElementById('summary');
table.querySelectorAll('th').forEach((th, col) => th.addEventListener('click', () => {
  const asc = th.dataset.order !== 'asc';
  table.querySelectorAll('th').forEach(h => delete h.dataset.order);
  th.dataset.order = asc ? 'asc' : 'desc';
  const num = th.dataset.type === 'number';
  const value = r => r.children[col].dataset.value;
  const rows = [...table.tBodies[0].rows].sort((a, b) => {
    const x = value(a), y = value(b);
    if (x === '' || y === '') return (x === '') - (y === '');
    const d = num ? Number(x) - Number(y) : x.localeCompare(y);
    return asc ? d : -d;
  });
  rows.forEach(r => table.tBodies[0].appendChild(r));
}));
"""

_PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>{style}</style>
</head>
<body>
<h1>{title}</h1>
<p class="meta">{summary}</p>
<table id="summary">
<thead><tr>{head}</tr></thead>
<tbody>
{rows}
</tbody>
</table>
{entries}
<script>{script}</script>
</body>
</html>
"""
