"""Blender in its own interpreter: finding it, its sidecar environment, running jobs in it.

The FBX and Alembic exports (and the tests that read every format back) use Blender's own
importers and exporters. Blender never lives in the project's environment: the ``bpy``
wheels for Python 3.11 (5.0.x) require numpy < 2. It is found, first found first, as

1. ``--blender PATH`` (``blender=`` here), then the ``TEXTMESH4D_BLENDER`` variable: a
   Blender executable (run as ``blender -b --factory-startup --python SCRIPT -- ARGS``) or
   a Python interpreter that imports ``bpy``;
2. the sidecar environment ``textmesh4d blender install`` creates in the user's cache
   folder (:func:`sidecar_dir`): a venv holding the ``bpy`` wheel that fits its Python.

A job list goes to the child script (``blender_child.py``, shipped beside this module and
run only by Blender) as a JSON file; it answers with a JSON report, its errors as one line.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from textmesh4d.errors import BlenderError, BlenderNotFoundError, ExportError
from textmesh4d.fileio import check_writable, storage_errors

ENV = "TEXTMESH4D_BLENDER"
"""The environment variable naming a Blender executable or a Python that imports bpy."""
CHILD = Path(__file__).with_name("blender_child.py")
"""The script Blender runs (it imports bpy, so the project never imports it)."""
BPY_FOR_PYTHON = {(3, 11): ("bpy==5.0.*", "numpy<2")}
"""What the sidecar installs per Python version; another Python gets the bpy wheel pip
finds for it."""
WAYS = (
    f"set {ENV} (or --blender PATH) to a Blender executable or a Python that imports bpy, "
    "or run `textmesh4d blender install`"
)
"""The one-line advice every 'no Blender' error ends with."""


@dataclass(frozen=True)
class Blender:
    """A Blender the jobs can run in."""

    path: Path
    """The executable: Blender itself, or a Python interpreter that imports bpy."""
    kind: str
    """``"blender"`` (the application) or ``"python"`` (bpy as a module)."""
    version: str
    """Blender's version string, e.g. ``5.0.1``."""
    source: str
    """How it was found: ``--blender``, ``TEXTMESH4D_BLENDER`` or ``sidecar``."""

    def command(self, script: Path, *args: str) -> list[str]:
        """The command line that runs ``script`` with ``args`` in this Blender."""
        if self.kind == "blender":
            return [str(self.path), "-b", "--factory-startup", "--python", str(script), "--", *args]
        return [str(self.path), str(script), *args]


def cache_dir() -> Path:
    """The user's cache folder for textmesh4d (XDG on Linux, the platforms' own elsewhere)."""
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or Path.home() / "AppData" / "Local"
    elif sys.platform == "darwin":
        base = Path.home() / "Library" / "Caches"
    else:
        base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "textmesh4d"


def sidecar_dir() -> Path:
    """The sidecar environment's folder."""
    return cache_dir() / "blender"


def _venv_python(venv: Path) -> Path:
    if sys.platform == "win32":
        return venv / "Scripts" / "python.exe"
    return venv / "bin" / "python"


def find_blender(path: str | os.PathLike | None = None) -> Blender:
    """The Blender to use: ``path``, else ``$TEXTMESH4D_BLENDER``, else the sidecar.

    Raises BlenderNotFoundError (one line naming both ways) when none is there, or when
    the one named is neither a Blender nor a Python that imports bpy.
    """
    if path:
        return probe(Path(path), "--blender")
    if os.environ.get(ENV):
        return probe(Path(os.environ[ENV]), ENV)
    python = _venv_python(sidecar_dir())
    if python.exists():
        return probe(python, "sidecar")
    raise BlenderNotFoundError(f"FBX and Alembic need Blender, and none was found: {WAYS}")


def probe(path: Path, source: str) -> Blender:
    """``path`` as a :class:`Blender`, after checking that it runs and what it is."""
    found = shutil.which(str(path)) if not path.exists() else str(path)
    if found is None or not os.access(found, os.X_OK) or Path(found).is_dir():
        raise BlenderNotFoundError(f"{source} {path}: no such executable; {WAYS}")
    return _probe(Path(found).absolute(), source)  # not resolve(): a venv's python is a link


def _output(args: list[str]) -> str:
    try:
        done = subprocess.run(args, capture_output=True, text=True, timeout=120, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return ""
    return done.stdout if done.returncode == 0 else ""


@functools.lru_cache(maxsize=8)
def _probe(path: Path, source: str) -> Blender:
    # both answer --version: "Blender 5.0.1 ..." or "Python 3.11.7"; a Python must import bpy
    first = (_output([str(path), "--version"]).split() or [""])[:2]
    if first[0] == "Blender" and len(first) == 2:
        return Blender(path, "blender", first[1], source)
    if first[0] == "Python":
        code = "import bpy; print('bpy', bpy.app.version_string)"
        words = (_output([str(path), "-c", code]).splitlines() or [""])[-1].split()
        if len(words) == 2 and words[0] == "bpy":
            return Blender(path, "python", words[1], source)
    raise BlenderNotFoundError(
        f"{source} {path}: neither a Blender executable nor a Python that imports bpy; {WAYS}"
    )


def run_jobs(jobs: list[dict], blender: Blender | None = None) -> list[dict]:
    """Run ``jobs`` (see ``blender_child.py``) in one Blender process; their results.

    Raises BlenderError with the child's one-line message when a job fails.
    """
    blender = blender or find_blender()
    with tempfile.TemporaryDirectory(prefix="textmesh4d-blender-") as tmp:
        jobs_path, report_path, log_path = (
            Path(tmp) / n for n in ("jobs.json", "report.json", "log")
        )
        jobs_path.write_text(json.dumps({"jobs": jobs}))
        with open(log_path, "w") as log:
            done = subprocess.run(
                blender.command(CHILD, str(jobs_path), str(report_path)),
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                check=False,
                cwd=tmp,
            )
        if report_path.exists():
            report = json.loads(report_path.read_text())
            if "error" in report:
                raise BlenderError(report["error"])
            return report["results"]
        lines = [ln for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()]
        last = lines[-1].strip() if lines else "no output"
        raise BlenderError(
            f"Blender ({blender.path}) stopped with exit code {done.returncode}: {last}"
        )


def blender_export(
    glb: str | os.PathLike,
    out: str | os.PathLike,
    *,
    fps: float | None = None,
    force: bool = False,
    blender: Blender | None = None,
) -> list[Path]:
    """Write the GLB ``glb`` (morph targets or a skin) as FBX or Alembic (``out``'s suffix)
    with Blender's exporters; returns the files written.

    FBX: the mesh, UVs, the texture embedded, and the shape-key animation, or the armature
    with its skin weights and one take per animation. Alembic: the evaluated vertices of
    every frame with UVs, ``out`` for one animation, ``<out stem>_<name>.abc`` for each of
    several. ``fps`` sets the output's rate (default: the GLB's). Each file is renamed into
    place only when complete; an existing one is kept without ``force``.
    """
    return blender_exports([(glb, out)], fps=fps, force=force, blender=blender)[0]


def blender_exports(
    pairs: list[tuple[str | os.PathLike, str | os.PathLike]],
    *,
    fps: float | None = None,
    force: bool = False,
    blender: Blender | None = None,
) -> list[list[Path]]:
    """:func:`blender_export` of each (glb, out) pair, all in one Blender process."""
    outs = [Path(out) for _, out in pairs]
    for out in outs:
        if out.suffix.lower() not in (".fbx", ".abc"):
            raise ExportError(f"{out}: Blender writes .fbx and .abc here")
        check_writable(out, force)
    blender = blender or find_blender()
    temps = []
    try:
        jobs = []
        for (glb, _), out in zip(pairs, outs):
            with storage_errors(out):  # the write seam's one line for a full or read-only folder
                out.parent.mkdir(parents=True, exist_ok=True)
                temps.append(
                    Path(tempfile.mkdtemp(prefix=f".{out.stem}.", suffix=".tmp", dir=out.parent))
                )
            fmt = out.suffix.lower().lstrip(".")
            src = str(Path(glb).resolve())
            jobs.append(
                {
                    "op": "export",
                    "src": src,
                    "format": fmt,
                    "out": str(temps[-1] / out.name),
                    "fps": fps,
                }
            )
        results = run_jobs(jobs, blender)
        moves = [
            [(Path(p), out.parent / Path(p).name) for p in result["written"]]
            for result, out in zip(results, outs)
        ]
        for _, final in (m for group in moves for m in group):
            check_writable(final, force)  # a clip's file beside out: nothing is replaced yet
        for src, final in (m for group in moves for m in group):
            with storage_errors(final):
                os.replace(src, final)
        return [[final for _, final in group] for group in moves]
    finally:
        for tmp in temps:
            shutil.rmtree(tmp, ignore_errors=True)


def sidecar_python(python: str | os.PathLike | None = None) -> Path:
    """The interpreter the sidecar venv is made from: ``python``, else this one when bpy
    has a wheel for it (3.11), else ``python3.11`` on the PATH."""
    if python:
        return Path(python)
    if sys.version_info[:2] in BPY_FOR_PYTHON:
        return Path(sys.executable)
    for major, minor in BPY_FOR_PYTHON:
        found = shutil.which(f"python{major}.{minor}")
        if found:
            return Path(found)
    raise BlenderNotFoundError(
        f"bpy 5.0 has wheels for Python 3.11, and this is {sys.version.split()[0]}: give "
        f"`textmesh4d blender install --python PYTHON3.11`, or set {ENV}"
    )


def install_sidecar(python: str | os.PathLike | None = None, *, force: bool = False) -> Blender:
    """Create the sidecar venv (:func:`sidecar_dir`) with bpy, unless it is there and works."""
    venv = sidecar_dir()
    marker = venv / ".installed"
    if marker.exists() and not force:
        try:
            return probe(_venv_python(venv), "sidecar")
        except BlenderNotFoundError:
            pass  # a broken environment is made again
    base = sidecar_python(python)
    if venv.exists():
        shutil.rmtree(venv)
    steps = [[str(base), "-m", "venv", str(venv)]]
    version = subprocess.run(
        [str(base), "-c", "import sys; print(*sys.version_info[:2])"],
        capture_output=True,
        text=True,
        check=False,
    ).stdout.split()
    wanted = BPY_FOR_PYTHON.get(tuple(int(v) for v in version[:2]), ("bpy",))
    pip = [str(_venv_python(venv)), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
    steps.append([*pip, *wanted])
    for step in steps:
        done = subprocess.run(step, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            lines = [ln for ln in (done.stderr + done.stdout).splitlines() if ln.strip()]
            last = lines[-1].strip() if lines else f"exit code {done.returncode}"
            raise BlenderNotFoundError(f"`{' '.join(step[:4])} ...` failed: {last}")
    blender = probe(_venv_python(venv), "sidecar")
    marker.write_text(f"{blender.version}\n")
    return blender
