"""The web app's settings: what ``textmesh4d app``'s options set."""

from __future__ import annotations

from dataclasses import dataclass, field

from textmesh4d.config import param
from textmesh4d.errors import ConfigError


@dataclass
class AppConfig:
    """Where the app listens, which runs it shows, and how it runs jobs."""

    host: str = "127.0.0.1"
    """Interface to bind; 127.0.0.1 keeps the page on this machine (reach it through an SSH
    tunnel from elsewhere)."""
    port: int = param(7860, ge=0, le=65535)
    """Port to listen on (0: any free port)."""
    runs: str = "runs"
    """Folder of run directories: new runs are written here, the Runs tab lists it, and it is
    (with the viewer's own files) the only folder whose files the app serves."""
    preset: str = "paper"
    """Preset selected when the page opens (paper or cpu-tiny)."""
    max_upload_mb: float = param(200.0, gt=0)
    """Largest mesh file Animate accepts, in megabytes."""
    share: bool = False
    """Ask Gradio for a public share link (off unless asked for)."""
    jobs_per_device: int = param(1, ge=1)
    """Jobs that run at the same time on one device; the others wait in the queue."""
    poll_seconds: float = param(1.0, gt=0, le=60)
    """How often the page reads a running job's progress."""
    default_overrides: list[str] = field(default_factory=list)
    """``key=value`` overrides added before the page's own to every new run (e.g. tiny step
    counts for a demonstration)."""
    viewer_dir: str | None = None
    """The viewer page's folder (default: the installed one, as ``textmesh4d view``)."""

    def check(self) -> None:
        if not self.host:
            raise ConfigError("host is empty")
        from textmesh4d.pipeline import PIPELINE_PRESETS

        if self.preset not in PIPELINE_PRESETS:
            raise ConfigError(
                f"unknown preset {self.preset!r} (known: {', '.join(PIPELINE_PRESETS)})"
            )
