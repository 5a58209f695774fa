"""The local HTTP server behind ``textmesh4d view``: one folder of results plus the viewer page.

It binds to 127.0.0.1 only and answers GET/HEAD for:

- ``/`` (``index.html``) and ``/main.js``: the viewer page, from the viewer folder;
- ``/vendor/three/build/…`` and ``/vendor/three/examples/jsm/…``: three.js's ES modules
  from ``<viewer folder>/node_modules/three`` (installed from the npm registry by
  ``make viewer``; nothing is fetched from a CDN, so it works offline);
- ``/files.json``: the .glb files of the served folder and the one to open first;
- ``/files/<path>``: files inside the served folder, and nothing outside it.

Requests whose ``Host`` is not ``127.0.0.1:<port>`` or ``localhost:<port>`` are refused, so a
web page that rebinds its own name to 127.0.0.1 cannot read the folder.

The viewer folder is, in this order: the ``viewer_dir`` argument, ``textmesh4d/viewer_dist``
inside an installed package, or ``viewer/`` at the root of a source checkout.
"""

from __future__ import annotations

import json
import shutil
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote, urlsplit

from textmesh4d.errors import ExportError

_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".mjs": "text/javascript; charset=utf-8",
    ".json": "application/json",
    ".glb": "model/gltf-binary",
    ".gltf": "model/gltf+json",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".mp4": "video/mp4",
    ".gif": "image/gif",
    ".bin": "application/octet-stream",
}
_THREE_PARTS = ("build", "examples/jsm")
"""The parts of the three package the page may load."""


def find_viewer_dir(viewer_dir: str | Path | None = None) -> Path:
    """The folder holding ``index.html``, ``main.js`` and ``node_modules/three``.

    Raises ExportError naming what is missing and how to install it.
    """
    if viewer_dir is not None:
        candidates = [Path(viewer_dir)]
    else:
        package = Path(__file__).resolve().parents[1]
        candidates = [package / "viewer_dist", package.parents[1] / "viewer"]
    for folder in candidates:
        if (folder / "index.html").is_file() and (folder / "main.js").is_file():
            if not (folder / "node_modules" / "three" / "build" / "three.module.js").is_file():
                raise ExportError(
                    f"three.js is not installed in {folder / 'node_modules'}: run `make viewer` "
                    f"(or `npm ci` in {folder})"
                )
            return folder
    raise ExportError(f"viewer page not found (looked in {', '.join(str(c) for c in candidates)})")


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    viewer_dir: Path
    folder: Path
    default_file: str | None


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args) -> None:  # noqa: A002 (the base class's name)
        pass  # the CLI prints the URL; request logs would drown it

    def do_HEAD(self) -> None:
        self._answer(head=True)

    def do_GET(self) -> None:
        self._answer(head=False)

    def _answer(self, head: bool) -> None:
        route = unquote(urlsplit(self.path).path)
        srv = self.server
        port = srv.server_address[1]
        if self.headers.get("Host") not in (f"127.0.0.1:{port}", f"localhost:{port}"):
            # a page elsewhere that rebinds its DNS name to 127.0.0.1 must not read the folder
            return self.send_error(HTTPStatus.FORBIDDEN)
        if route in ("/", "/index.html"):
            return self._file(srv.viewer_dir / "index.html", head)
        if route == "/main.js":
            return self._file(srv.viewer_dir / "main.js", head)
        if route == "/files.json":
            return self._bytes(json.dumps(self._listing()).encode(), ".json", head)
        if route.startswith("/vendor/three/"):
            rest = route[len("/vendor/three/") :]
            if any(rest.startswith(part + "/") for part in _THREE_PARTS):
                return self._file(
                    srv.viewer_dir / "node_modules" / "three" / rest,
                    head,
                    srv.viewer_dir / "node_modules" / "three",
                )
        if route.startswith("/files/"):
            return self._file(srv.folder / route[len("/files/") :], head, srv.folder)
        self.send_error(HTTPStatus.NOT_FOUND)

    def _listing(self) -> dict:
        folder = self.server.folder
        files = sorted(
            str(p.relative_to(folder).as_posix()) for p in folder.rglob("*.glb") if p.is_file()
        )
        default = self.server.default_file or (files[0] if files else None)
        return {"files": files, "default": default}

    def _file(self, path: Path, head: bool, root: Path | None = None) -> None:
        path = path.resolve()
        if root is not None and not path.is_relative_to(root.resolve()):
            return self.send_error(HTTPStatus.NOT_FOUND)
        if not path.is_file():
            return self.send_error(HTTPStatus.NOT_FOUND)
        self.send_response(HTTPStatus.OK)
        self.send_header(
            "Content-Type", _TYPES.get(path.suffix.lower(), "application/octet-stream")
        )
        self.send_header("Content-Length", str(path.stat().st_size))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        if not head:
            with open(path, "rb") as fh:
                shutil.copyfileobj(fh, self.wfile)

    def _bytes(self, data: bytes, suffix: str, head: bool) -> None:
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", _TYPES[suffix])
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        if not head:
            self.wfile.write(data)


class ViewerServer:
    """A running viewer server; a context manager that stops it on exit."""

    def __init__(self, path: str | Path, *, port: int = 0, viewer_dir: str | Path | None = None):
        path = Path(path)
        if not path.exists():
            raise ExportError(f"{path}: no such file or folder")
        if path.is_file() and path.suffix.lower() != ".glb":
            raise ExportError(f"{path}: the viewer opens .glb files (or a folder holding them)")
        folder, default = (path.parent, path.name) if path.is_file() else (path, None)
        if not 0 <= port <= 65535:
            raise ExportError(f"port must be in 0..65535, got {port}")
        viewer = find_viewer_dir(viewer_dir)
        try:
            self._server = _Server(("127.0.0.1", port), _Handler)
        except OSError as exc:
            raise ExportError(f"cannot listen on 127.0.0.1:{port} ({exc.strerror})") from None
        self._server.viewer_dir = viewer
        self._server.folder = folder.resolve()
        self._server.default_file = default
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return int(self._server.server_address[1])

    @property
    def url(self) -> str:
        """The page's address, e.g. ``http://127.0.0.1:8765/``."""
        return f"http://127.0.0.1:{self.port}/"

    def start(self) -> ViewerServer:
        """Serve in a background thread."""
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve in this thread until interrupted."""
        self._server.serve_forever()

    def close(self) -> None:
        if self._thread is not None:
            self._server.shutdown()
            self._thread.join()
            self._thread = None
        self._server.server_close()

    def __enter__(self) -> ViewerServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def serve(path: str | Path, *, port: int = 0, viewer_dir: str | Path | None = None) -> ViewerServer:
    """Start serving ``path`` (a .glb or a folder) in a background thread; use as ``with``."""
    return ViewerServer(path, port=port, viewer_dir=viewer_dir).start()
