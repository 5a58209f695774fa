"""The three.js viewer page inside the web app: ``/viewer/<run>/`` plays that run's GLB.

The same page as ``textmesh4d view`` (viewer/index.html and main.js), served under a prefix
per run directory so that its relative requests land here:

- ``/viewer/<run>/`` and ``/viewer/<run>/main.js``: the page;
- ``/viewer/<run>/vendor/three/{build,examples/jsm}/...``: three.js from the viewer's
  ``node_modules`` (nothing from a CDN);
- ``/viewer/<run>/files.json``: the run's .glb files, ``animation.glb`` first;
- ``/viewer/<run>/files/<path>``: files inside that run directory, and nothing outside it.

``<run>`` is the name of a folder directly inside the runs folder.
"""

from __future__ import annotations

from pathlib import Path
from urllib.parse import quote

from textmesh4d.app.runs import child_run, inside

_THREE_PARTS = ("build/", "examples/jsm/")
_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".json": "application/json",
    ".glb": "model/gltf-binary",
    ".png": "image/png",
    ".mp4": "video/mp4",
    ".gif": "image/gif",
}
PREFIX = "/viewer"
"""Where the routes are mounted."""


def viewer_url(run_name: str, file: str | None = None) -> str:
    """The page's path for run ``run_name`` (optionally opening ``file`` of it)."""
    url = f"{PREFIX}/{quote(run_name)}/"
    return url + (f"?file={quote(file)}" if file else "")


def file_url(run_name: str, rel: str) -> str:
    """The path of file ``rel`` of run ``run_name`` (thumbnails, previews)."""
    return f"{PREFIX}/{quote(run_name)}/files/{quote(rel)}"


def mount_viewer(app, runs: Path, viewer_dir: Path) -> None:
    """Add the viewer routes to the FastAPI/Starlette ``app`` serving the run folders of ``runs``."""
    from starlette.responses import FileResponse, JSONResponse, PlainTextResponse, Response
    from starlette.routing import Route

    runs = runs.resolve()
    three = (viewer_dir / "node_modules" / "three").resolve()

    def not_found() -> Response:
        return PlainTextResponse("not found", status_code=404)

    def run_dir(name: str) -> Path | None:
        return child_run(runs, name)

    def send(path: Path, root: Path) -> Response:
        if not path.is_file() or not inside(root, path):
            return not_found()
        media = _TYPES.get(path.suffix.lower(), "application/octet-stream")
        return FileResponse(path, media_type=media, headers={"Cache-Control": "no-store"})

    async def page(request) -> Response:
        run = run_dir(request.path_params["run"])
        if run is None:
            return not_found()
        rest = request.path_params.get("rest", "")
        if rest in ("", "index.html"):
            return send(viewer_dir / "index.html", viewer_dir)
        if rest == "main.js":
            return send(viewer_dir / "main.js", viewer_dir)
        if rest == "files.json":
            files = sorted(p.relative_to(run).as_posix() for p in run.rglob("*.glb") if p.is_file())
            default = "animation.glb" if "animation.glb" in files else (files[0] if files else None)
            return JSONResponse({"files": files, "default": default})
        if rest.startswith("vendor/three/"):
            part = rest[len("vendor/three/") :]
            if part.startswith(_THREE_PARTS):
                return send(three / part, three)
        if rest.startswith("files/"):
            return send(run / rest[len("files/") :], run)
        return not_found()

    for path in (f"{PREFIX}/{{run}}/", f"{PREFIX}/{{run}}/{{rest:path}}"):
        app.router.routes.insert(0, Route(path, page, methods=["GET", "HEAD"]))
