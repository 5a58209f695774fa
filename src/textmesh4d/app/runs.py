"""Reading run directories for the web app: status, live progress, previews, results, the list.

Everything here reads what the pipeline writes (``config.json``, ``progress.json``,
``metrics.json``, ``previews/``, the exports; docs/pipeline.md) plus ``app.json``, the job
record the app keeps beside them (kind, status, error line, times). Nothing here imports
torch or Gradio.
"""

from __future__ import annotations

import json
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from textmesh4d.fileio import write_json, write_with
from textmesh4d.pipeline import CHECKPOINT_NAME
from textmesh4d.progress import read_progress
from textmesh4d.rundir import CONFIG_NAME, METRICS_NAME

JOB_NAME = "app.json"
"""The app's record of the job that made a run directory."""
WORKER_LOG_NAME = "app.log"
"""What the job's worker process printed (stdout and stderr)."""
OBJ_ZIP_NAME = "animation_obj.zip"
"""The OBJ sequence folder as one download."""


def read_json(path: Path) -> dict[str, Any] | None:
    """A JSON object from ``path``, or None when it is missing, torn or not an object."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write_job(run_dir: Path, **fields: Any) -> dict[str, Any]:
    """Update ``app.json`` of ``run_dir`` with ``fields`` (atomically) and return the record."""
    record = read_json(run_dir / JOB_NAME) or {}
    record.update(fields)
    write_json(run_dir / JOB_NAME, record)
    return record


@dataclass
class RunInfo:
    """One run directory as the Runs tab shows it."""

    name: str
    """Folder name under the runs folder."""
    path: Path
    """The run directory."""
    prompt: str
    """The run's prompt."""
    preset: str
    """The preset it started from."""
    kind: str
    """``generate`` or ``animate``."""
    status: str
    """``queued``, ``running``, ``done``, ``failed``, ``stopped`` or ``interrupted``."""
    modified: float
    """Time of the newest of its record files (seconds since the epoch)."""
    sheet: Path | None
    """Its contact sheet, else its latest preview, else None."""

    @property
    def resumable(self) -> bool:
        """A checkpoint exists and the run is neither finished nor in the queue."""
        return (
            self.status in ("failed", "stopped", "interrupted")
            and (self.path / CHECKPOINT_NAME).is_file()
        )

    @property
    def glb(self) -> Path | None:
        """The animation's GLB when the run wrote one."""
        path = self.path / "animation.glb"
        return path if path.is_file() else None


def run_status(run_dir: Path, live: bool = False) -> str:
    """The status of ``run_dir``; ``live``: its job is in this app's queue right now."""
    job = read_json(run_dir / JOB_NAME) or {}
    status = job.get("status")
    metrics = read_json(run_dir / METRICS_NAME) or {}
    if metrics.get("finished"):
        return "done"
    if status in ("queued", "running"):
        return status if live else "interrupted"
    if status in ("failed", "stopped"):
        return status
    return "interrupted"


def latest_preview(run_dir: Path) -> Path | None:
    """The newest image in ``RUN/previews`` (None before the first one)."""
    folder = run_dir / "previews"
    if not folder.is_dir():
        return None
    images = [p for p in folder.glob("*.png") if p.is_file()]
    return max(images, key=lambda p: (p.stat().st_mtime_ns, p.name)) if images else None


def run_info(run_dir: Path, live: bool = False) -> RunInfo | None:
    """The Runs-tab row of ``run_dir``, or None when it is not a run directory."""
    config = read_json(run_dir / CONFIG_NAME)
    if config is None:
        return None
    stamps = [
        p.stat().st_mtime
        for p in (run_dir / CONFIG_NAME, run_dir / METRICS_NAME, run_dir / JOB_NAME)
        if p.is_file()
    ]
    sheet = run_dir / "animation_sheet.png"
    return RunInfo(
        name=run_dir.name,
        path=run_dir,
        prompt=str(config.get("prompt", "")),
        preset=str(config.get("preset", "")),
        kind="animate" if config.get("from_mesh") else "generate",
        status=run_status(run_dir, live),
        modified=max(stamps),
        sheet=sheet if sheet.is_file() else latest_preview(run_dir),
    )


def list_runs(runs: Path, live: set[str] = frozenset()) -> list[RunInfo]:
    """The run directories directly under ``runs``, newest first (``live``: names in the queue)."""
    if not runs.is_dir():
        return []
    infos = [
        info
        for child in runs.iterdir()
        if child.is_dir() and not child.name.startswith(".")
        if (info := run_info(child, child.name in live)) is not None
    ]
    return sorted(infos, key=lambda i: (i.modified, i.name), reverse=True)


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.0f} s"
    minutes, secs = divmod(int(round(seconds)), 60)
    if minutes < 60:
        return f"{minutes} min {secs:02d} s"
    return f"{minutes // 60} h {minutes % 60:02d} min"


def describe_progress(progress: dict[str, Any] | None, now: float | None = None) -> str:
    """One line from ``progress.json``: stage, step/total, losses, elapsed and remaining time."""
    if not progress:
        return "starting: loading the priors"
    if progress.get("state") == "done":
        return "finishing: every result is written; the worker process is exiting"
    now = time.time() if now is None else now
    stage, phase = progress.get("stage", "?"), progress.get("phase", "?")
    # "done" on this line would read as the job's end: a stage's last phase says "finished"
    where = stage if phase == stage else f"{stage} {'finished' if phase == 'done' else phase}"
    step, total = progress.get("step", 0), progress.get("total", 0)
    parts = [f"running: {where}" + (f" step {step}/{total}" if total else "")]
    losses = progress.get("losses") or {}
    if losses:
        parts.append(", ".join(f"{k} {v:.4g}" for k, v in list(losses.items())[:6]))
    since = max(0.0, now - float(progress.get("updated", now)))
    elapsed = float(progress.get("elapsed_seconds", 0.0)) + since
    timing = f"elapsed {_duration(elapsed)}"
    remaining = progress.get("remaining_seconds")
    if remaining is not None:
        timing += f", about {_duration(max(0.0, remaining - since))} left in this phase"
    parts.append(timing)
    return " | ".join(parts)


def job_line(run_dir: Path, status: str, position: int | None = None, device: str = "") -> str:
    """The page's progress text for the job of ``run_dir`` in state ``status``."""
    job = read_json(run_dir / JOB_NAME) or {}
    if status == "queued":
        place = f"place {position} in the queue" if position else "in the queue"
        return f"queued: {place} for {device or 'the device'}"
    if status == "running":
        progress = read_progress(run_dir)
        if progress and float(progress.get("updated", 0.0)) < float(job.get("started") or 0.0):
            progress = None  # an earlier execution's (a resume still loading)
        return describe_progress(progress)
    if status == "done":
        progress = read_progress(run_dir) or {}
        return f"done: {run_dir.name} in {_duration(progress.get('elapsed_seconds'))}"
    if status == "stopped":
        return f"stopped: {job.get('error') or 'on request'} (resume it under Runs)"
    if status == "failed":
        return f"failed: {job.get('error') or 'the worker process failed'}"
    return f"{status}: {run_dir.name}"


def obj_zip(run_dir: Path) -> Path | None:
    """``animation_obj.zip``: the OBJ sequence folder in one file (written once, atomically)."""
    folder = run_dir / "animation_obj"
    if not folder.is_dir():
        return None
    out = run_dir / OBJ_ZIP_NAME
    files = sorted(p for p in folder.iterdir() if p.is_file())
    newest = max((p.stat().st_mtime for p in files), default=0.0)
    if out.is_file() and out.stat().st_mtime >= newest:
        return out

    def write(tmp: Path) -> None:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as archive:
            for p in files:
                archive.write(p, f"{folder.name}/{p.name}")

    return write_with(out, write)


def downloads(run_dir: Path) -> list[Path]:
    """The result files offered for download: GLB, USD (+ its texture), OBJ zip, MP4."""
    names = ("animation.glb", "animation.usd", "animation_texture.png")
    files = [run_dir / n for n in names if (run_dir / n).is_file()]
    zipped = obj_zip(run_dir)
    if zipped is not None:
        files.append(zipped)
    if (run_dir / "animation.mp4").is_file():
        files.append(run_dir / "animation.mp4")
    return files


def metrics_summary(run_dir: Path) -> dict[str, Any]:
    """The parts of ``metrics.json`` worth reading on the page (no per-step loss curves)."""
    metrics = read_json(run_dir / METRICS_NAME) or {}
    curves = metrics.get("loss_curves") or {}
    out = {k: v for k, v in metrics.items() if k != "loss_curves"}
    out["final_losses"] = {k: v[-1] for k, v in curves.items() if isinstance(v, list) and v}
    return out


def child_run(runs: Path, name: str | None) -> Path | None:
    """``runs/name`` when ``name`` is a plain folder name directly inside ``runs``, else None."""
    if not name or name.startswith(".") or "/" in name or "\\" in name:
        return None
    path = runs / name
    return path if path.is_dir() and inside(runs, path) else None


def inside(root: Path, path: Path) -> bool:
    """Whether ``path`` resolves to a place inside ``root`` (symbolic links followed)."""
    try:
        return Path(os.path.realpath(path)).is_relative_to(os.path.realpath(root))
    except (OSError, ValueError):
        return False
