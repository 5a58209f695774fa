"""The ``textmesh4d app`` command (registered in textmesh4d/cli.py; Gradio imported when run)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def app_command(
    host: Annotated[
        str, typer.Option("--host", help="Interface to bind (0.0.0.0: every interface).")
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", help="Port (0: any free port).")] = 7860,
    runs: Annotated[
        Path, typer.Option("--runs", help="Folder of run directories (written, listed, served).")
    ] = Path("runs"),
    preset: Annotated[
        str, typer.Option("--preset", help="Preset selected when the page opens.")
    ] = "paper",
    max_upload_mb: Annotated[
        float, typer.Option("--max-upload-mb", help="Largest mesh upload for Animate, in MB.")
    ] = 200.0,
    share: Annotated[
        bool, typer.Option("--share", help="Ask Gradio for a public share link (off by default).")
    ] = False,
    jobs_per_device: Annotated[
        int, typer.Option("--jobs-per-device", help="Jobs running at once on one device.")
    ] = 1,
    overrides: Annotated[
        list[str] | None,
        typer.Option("--set", help="key=value added to every new run's overrides (repeatable)."),
    ] = None,
    viewer_dir: Annotated[
        Path | None,
        typer.Option("--viewer-dir", help="The viewer page's folder (default: the installed one)."),
    ] = None,
) -> None:
    """Serve the local web page: type a prompt, watch the run take shape, play the result."""
    from textmesh4d.app.config import AppConfig
    from textmesh4d.config import validate
    from textmesh4d.errors import ConfigError

    config = AppConfig(
        host=host,
        port=port,
        runs=str(runs),
        preset=preset,
        max_upload_mb=max_upload_mb,
        share=share,
        jobs_per_device=jobs_per_device,
        default_overrides=list(overrides or []),
        viewer_dir=None if viewer_dir is None else str(viewer_dir),
    )
    validate(config)  # bad options fail before the slow imports
    if config.default_overrides:
        from textmesh4d.pipeline import resolve_config

        resolve_config(config.preset, prompt="check", overrides=config.default_overrides)
    try:
        import gradio  # noqa: F401
    except ImportError:
        raise ConfigError("the web app needs Gradio: pip install 'textmesh4d[app]'") from None
    from textmesh4d.app.server import AppServer

    server = AppServer(config).start()
    typer.echo(f"textmesh4d app at {server.url} (runs in {server.runs}; Ctrl-C to stop)")
    if server.share_url:
        typer.echo(f"public share link: {server.share_url}")
    try:
        server.wait()
    finally:
        server.close()
        typer.echo("stopped")
