"""The batch manifest: ``DIR/manifest.jsonl``, one JSON object a line, one line per job.

The driver rewrites the whole file atomically whenever a job changes status, so a reader
(``textmesh4d batch --status DIR``, ``textmesh4d report DIR``, a script) always sees a
complete file. Paths in it are relative to DIR. The fields are those of
:class:`ManifestEntry`; what a finished run measured is read from its ``metrics.json``
(:func:`summarize_run`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from textmesh4d.errors import ConfigError
from textmesh4d.fileio import write_json, write_text

MANIFEST_NAME = "manifest.jsonl"
"""File name of the manifest inside a batch directory."""
ATTEMPT_NAME = "attempt.json"
"""The batch task's record of the attempt that last ran a run directory's pipeline (written
when the pipeline returns): what the manifest keeps of a run whose end a killed driver never
heard."""
ATTEMPT_KEYS = (
    "attempt_seconds",
    "peak_memory",
    "node",
    "node_id",
    "cuda_visible_devices",
    "started_at",
    "ended_at",
)
"""The fields of a manifest entry that describe the attempt that last ran the job."""
STATUSES = ("done", "failed", "running", "pending")
"""A job's status: finished, failed with its error, running now, or not (yet) running."""
GEOMETRY_KEYS = ("flipped_fraction", "edge_distortion", "jitter", "volume_ratio")
"""The sequence metrics the manifest keeps (each the mean over the frames)."""


@dataclass
class ManifestEntry:
    """One job's line of the manifest."""

    job: str
    """The job's name, which is also its run directory's name."""
    prompt: str
    """The text prompt."""
    seed: int
    """The job's seed."""
    kind: str = "generate"
    """``generate`` (text → 4D) or ``animate`` (a given mesh)."""
    mesh: str | None = None
    """The mesh an ``animate`` job animates."""
    status: str = "pending"
    """done, failed, running or pending."""
    stage: str | None = None
    """The pipeline stage of the run's last checkpoint (static, dynamic, export, done)."""
    run_dir: str = ""
    """The run directory, relative to the batch directory."""
    exports: dict[str, str] = field(default_factory=dict)
    """Format → exported file, relative to the batch directory."""
    wall_time_seconds: float | None = None
    """The run's wall time (its stages summed over every attempt, from its metrics)."""
    attempt_seconds: float | None = None
    """Wall time of the task that last ran the job, as the task measured it."""
    peak_memory: dict[str, int] | None = None
    """Peak memory of the job's last attempt: ``cpu_max_rss_bytes`` and, on a GPU,
    ``cuda_max_allocated_bytes``, from the run's metrics.json (the pipeline's peaks), else as
    the task measured them (a job that failed before its run wrote metrics)."""
    clip_score: float | None = None
    """CLIP score of the renders against the prompt (None when not computed)."""
    clip_reason: str | None = None
    """Why there is no CLIP score (e.g. the CLIP weights are not cached)."""
    geometry: dict[str, float | None] = field(default_factory=dict)
    """Means over the frames of flipped_fraction, edge_distortion, jitter, volume_ratio."""
    error: str | None = None
    """A failed job's one-line error."""
    node: str | None = None
    """Address of the Ray node that last ran the job."""
    node_id: str | None = None
    """Ray's id of that node (two raylets on one machine share an address)."""
    cuda_visible_devices: str | None = None
    """The GPU ids Ray gave the job's last attempt (its CUDA_VISIBLE_DEVICES; empty: none)."""
    started_at: float | None = None
    """When the job's last attempt started (seconds since the epoch, on its node's clock)."""
    ended_at: float | None = None
    """When the pipeline of the job's last attempt returned (for one that failed before its
    pipeline ran: when the task ended; seconds since the epoch, on its node's clock)."""

    def to_json(self) -> str:
        """The entry as one line of JSON."""
        return json.dumps(dataclasses.asdict(self), sort_keys=False)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ManifestEntry:
        """An entry from a parsed manifest line (unknown keys ignored)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


def manifest_path(batch_dir: str | Path) -> Path:
    """``DIR/manifest.jsonl``."""
    return Path(batch_dir) / MANIFEST_NAME


def write_manifest(batch_dir: str | Path, entries: list[ManifestEntry]) -> Path:
    """Replace the manifest with ``entries``, atomically."""
    text = "".join(e.to_json() + "\n" for e in entries)
    return write_text(manifest_path(batch_dir), text)


def read_manifest(batch_dir: str | Path) -> list[ManifestEntry]:
    """The manifest's entries (ConfigError when DIR has none or it is unreadable)."""
    path = manifest_path(batch_dir)
    if not path.is_file():
        raise ConfigError(f"{batch_dir} is not a batch directory (no {MANIFEST_NAME})")
    entries = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            entries.append(ManifestEntry.from_dict(json.loads(line)))
        except (json.JSONDecodeError, TypeError) as exc:
            raise ConfigError(f"{path}:{number}: not a manifest entry ({exc})") from None
    return entries


def read_metrics(run_dir: str | Path) -> dict[str, Any] | None:
    """A run directory's ``metrics.json`` (None when missing or unreadable)."""
    try:
        return json.loads((Path(run_dir) / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def write_attempt(run_dir: str | Path, record: dict[str, Any]) -> Path:
    """Replace the run directory's ``attempt.json`` with ``record`` (ATTEMPT_KEYS), atomically."""
    return write_json(Path(run_dir) / ATTEMPT_NAME, {k: record.get(k) for k in ATTEMPT_KEYS})


def read_attempt(run_dir: str | Path) -> dict[str, Any]:
    """The run directory's attempt record, its unknown fields left out ({} when it has none)."""
    try:
        data = json.loads((Path(run_dir) / ATTEMPT_NAME).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}
    if not isinstance(data, dict):
        return {}
    return {k: data[k] for k in ATTEMPT_KEYS if data.get(k) is not None}


def summarize_run(entry: ManifestEntry, batch_dir: str | Path) -> ManifestEntry:
    """``entry`` with what its run directory's metrics say: stage, exports, wall time, peak
    memory, CLIP, geometry (fields the metrics lack keep the entry's values)."""
    batch_dir = Path(batch_dir)
    metrics = read_metrics(batch_dir / entry.run_dir)
    if metrics is None:
        return entry
    out = dataclasses.replace(entry, stage=metrics.get("stage"))
    wall = metrics.get("wall_time_seconds") or {}
    out.wall_time_seconds = float(sum(wall.values())) if wall else None
    peak = metrics.get("peak_memory")
    if isinstance(peak, dict):  # the run's own peaks, when it recorded them
        out.peak_memory = _run_peaks(peak) or out.peak_memory
    exports = metrics.get("exports") or {}
    out.exports = {k: str(Path(entry.run_dir) / v) for k, v in exports.items()}
    clip = metrics.get("clip")
    if isinstance(clip, dict):
        out.clip_score = clip.get("clip_score")
        out.clip_reason = clip.get("reason") if out.clip_score is None else None
    geometry = metrics.get("geometry")
    if isinstance(geometry, dict):
        out.geometry = {k: geometry.get(f"{k}_mean") for k in GEOMETRY_KEYS}
    return out


def _run_peaks(peak: dict[str, Any]) -> dict[str, int]:
    """The byte counts of metrics.json's peak_memory; the CUDA peak is the largest of its
    phases' (the pipeline resets CUDA's peak at every phase, so the top-level number is the
    last phase's)."""
    numbers = {
        k: int(v) for k, v in peak.items() if k.endswith("_bytes") and isinstance(v, int | float)
    }
    phases = peak.get("phases")
    cuda = [
        int(r["cuda_peak_allocated_mib"] * 2**20)
        for r in (phases.values() if isinstance(phases, dict) else ())
        if isinstance(r, dict) and isinstance(r.get("cuda_peak_allocated_mib"), int | float)
    ]
    if cuda:
        numbers["cuda_max_allocated_bytes"] = max(
            [numbers.get("cuda_max_allocated_bytes", 0), *cuda]
        )
    return numbers


def _number(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def status_table(entries: list[ManifestEntry]) -> str:
    """The manifest as a plain-text table (one row per job) and a count per status."""
    header = ("job", "status", "stage", "wall s", "peak MiB", "clip", "flipped", "jitter")
    rows = [header]
    for e in entries:
        rss = (e.peak_memory or {}).get("cpu_max_rss_bytes")
        rows.append(
            (
                e.job,
                e.status,
                e.stage or "-",
                _number(e.wall_time_seconds, ".1f"),
                _number(None if rss is None else rss / 2**20, ".0f"),
                _number(e.clip_score, ".3f"),
                _number(e.geometry.get("flipped_fraction"), ".4f"),
                _number(e.geometry.get("jitter"), ".4g"),
            )
        )
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(header))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines += [f"  {e.job}: {e.error}" for e in entries if e.error]
    counts = {s: sum(e.status == s for e in entries) for s in STATUSES}
    lines.append(", ".join(f"{n} {s}" for s, n in counts.items()) + f" of {len(entries)} jobs")
    return "\n".join(lines)
