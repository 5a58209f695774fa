"""Starting and stopping the web app: Gradio's server, the viewer routes and the job queue.

Gradio serves files only from the runs folder and the viewer's own folder (its
``allowed_paths``); its cache and its uploads go to ``RUNS/.gradio`` (``GRADIO_TEMP_DIR``),
and uploaded meshes are copied to ``RUNS/uploads/`` under generated names. The server binds
127.0.0.1 unless ``host`` says otherwise and asks for no share link unless ``share`` is set;
bound to a loopback address, it answers only requests whose Host is a loopback name.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

from textmesh4d.app.config import AppConfig
from textmesh4d.app.jobs import JobQueue
from textmesh4d.app.submit import Submitter
from textmesh4d.config import validate
from textmesh4d.errors import ConfigError

GRADIO_DIR = ".gradio"
"""Folder of the runs folder holding Gradio's cache and uploads."""
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
"""Host names a loopback-bound app answers to (any port: an SSH tunnel may change it)."""


def host_name(header: str) -> str:
    """The name part of a Host header: ``localhost:8000`` → ``localhost``, ``[::1]:80`` → ``::1``."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[1:].split("]", 1)[0]
    return header.rsplit(":", 1)[0] if header.count(":") == 1 else header


class LoopbackHostOnly:
    """ASGI middleware: refuse requests whose Host is not a loopback name (403).

    A page elsewhere that rebinds its own DNS name to 127.0.0.1 reaches the port but sends
    its own name as Host, so it can neither read the runs nor start jobs.
    """

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] in ("http", "websocket"):
            headers = dict(scope.get("headers") or [])
            name = host_name(headers.get(b"host", b"").decode("latin-1"))
            if name not in LOOPBACK_NAMES:
                if scope["type"] == "websocket":
                    await send({"type": "websocket.close", "code": 1008})
                    return
                await send({"type": "http.response.start", "status": 403, "headers": []})
                await send({"type": "http.response.body", "body": b"forbidden host"})
                return
        await self.app(scope, receive, send)


def free_port(host: str) -> int:
    """A port that is free on ``host`` right now."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class AppServer:
    """The running app; ``start()`` serves in the background, ``close()`` stops jobs and server."""

    def __init__(self, config: AppConfig) -> None:
        from textmesh4d.export.viewer_server import find_viewer_dir

        validate(config)
        self.config = config
        self.runs = Path(config.runs).resolve()
        try:
            self.runs.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(
                f"--runs {config.runs}: cannot use it as a folder ({exc.strerror})"
            ) from None
        self.viewer_dir = find_viewer_dir(config.viewer_dir).resolve()
        # Gradio reads its cache folder when imported: set it first (uploads land there too)
        os.environ["GRADIO_TEMP_DIR"] = str(self.runs / GRADIO_DIR)
        os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
        from textmesh4d.app.page import build_page

        self.queue = JobQueue(config.jobs_per_device)
        self.submitter = Submitter(config, self.queue)
        self.submitter.runs = self.runs
        self.page = build_page(config, self.queue, self.submitter)
        self.url: str | None = None
        self.share_url: str | None = None

    def start(self) -> AppServer:
        from starlette.middleware import Middleware

        from textmesh4d.app.page import CSS
        from textmesh4d.app.viewer import mount_viewer

        c = self.config
        port = c.port or free_port(c.host)
        loopback = host_name(c.host) in LOOPBACK_NAMES and not c.share
        middleware = [Middleware(LoopbackHostOnly)] if loopback else []
        try:
            _, url, share = self.page.launch(
                server_name=c.host,
                server_port=port,
                share=c.share,
                prevent_thread_lock=True,
                inbrowser=False,
                quiet=True,
                show_error=True,
                allowed_paths=[str(self.runs), str(self.viewer_dir)],
                max_file_size=int(c.max_upload_mb * 1e6),  # bytes, as Submitter counts them
                css=CSS,
                ssr_mode=False,
                footer_links=[],
                app_kwargs={"middleware": middleware},
            )
        except OSError:  # Gradio's message names its own launch() parameters
            raise ConfigError(
                f"cannot listen on {c.host}:{port} (in use, or not this machine's address; "
                "choose another with --port or --host)"
            ) from None
        mount_viewer(self.page.app, self.runs, self.viewer_dir)
        self.url, self.share_url = url, share
        return self

    def wait(self) -> None:
        """Serve until interrupted (Ctrl-C)."""
        self.page.block_thread()

    def close(self) -> None:
        self.queue.close()
        self.page.close()
