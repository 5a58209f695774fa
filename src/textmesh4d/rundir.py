"""Run directories: one folder per job holding everything it produced.

A run directory holds the resolved config the job ran with (``config.json``), its
measured numbers (``metrics.json``), a log (``run.log``) and the job's own outputs
(exports, previews, checkpoints), each addressed through :meth:`RunDirectory.path_for`.

Example::

    run = RunDirectory("runs/demo", force=False)   # OutputExistsError if non-empty
    run.save_config(cfg)                           # runs/demo/config.json
    with run.logging():                            # log records also go to runs/demo/run.log
        ...
    run.write_metrics({"chamfer": 0.01})           # runs/demo/metrics.json (atomic)

Opening a folder that exists and is not empty is refused unless ``force`` is given; with
``force`` the files a job writes are replaced one by one (each write is atomic) and files
it does not write are left alone.

A pipeline run holds :meth:`RunDirectory.claim` while it writes: an exclusive ``flock`` on
the folder itself, which the kernel drops when the process ends, however it ends (SIGKILL
included). A second process that claims the same folder waits up to its ``wait_seconds``
and then gets :class:`~textmesh4d.errors.RunInUseError`. Where the file system refuses
``flock`` on a folder (some network mounts) the claim holds nothing and says so in the log.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from textmesh4d.config import save_config
from textmesh4d.errors import OutputExistsError, RunInUseError
from textmesh4d.fileio import storage_errors, write_json
from textmesh4d.progress import PROGRESS_NAME

CONFIG_NAME = "config.json"
"""File name of the resolved config inside a run directory."""
METRICS_NAME = "metrics.json"
"""File name of the metrics inside a run directory."""
LOG_NAME = "run.log"
"""File name of the log inside a run directory."""

_LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
_CLAIM_POLL_SECONDS = 0.2

log = logging.getLogger(__name__)

try:  # POSIX; elsewhere a claim holds nothing
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None


def default_run_path(stem: str) -> Path:
    """``runs/<stem>-<date>-<time>``: where a job writes when no ``--out`` is given."""
    return Path("runs") / f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}"


@contextlib.contextmanager
def hold(path: Path, wait_seconds: float, busy: Callable[[], str]) -> Iterator[None]:
    """An exclusive ``flock`` on ``path`` (a folder, or a lock file created when missing) for
    the block; the kernel drops it when the process ends. Another process's hold is waited
    for up to ``wait_seconds``, then RunInUseError with ``busy()`` as its message."""
    if fcntl is None:
        yield
        return
    flags = os.O_RDONLY if path.is_dir() else os.O_RDONLY | os.O_CREAT
    with storage_errors(path):
        fd = os.open(path, flags, 0o644)
    try:
        deadline = time.monotonic() + wait_seconds
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as exc:
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    log.warning("%s: cannot hold it (%s); not claimed", path, exc)
                    break
                if time.monotonic() >= deadline:
                    raise RunInUseError(busy()) from None
                time.sleep(_CLAIM_POLL_SECONDS)
        yield
    finally:
        os.close(fd)  # drops the lock


class RunDirectory:
    """A job's output folder: config, metrics, log and named outputs.

    ``path`` is created (with its parents) when missing. An existing folder that is not
    empty raises :class:`~textmesh4d.errors.OutputExistsError` unless ``force`` is set.
    """

    def __init__(self, path: str | os.PathLike, force: bool = False) -> None:
        self.path = Path(path)
        self.force = force
        if self.path.exists() and not self.path.is_dir():
            raise OutputExistsError(f"{self.path} exists and is not a folder")
        if self.path.is_dir() and any(self.path.iterdir()) and not force:
            raise OutputExistsError(
                f"{self.path} exists and is not empty; pass --force to reuse it"
            )
        with storage_errors(self.path):
            self.path.mkdir(parents=True, exist_ok=True)

    def __repr__(self) -> str:
        return f"RunDirectory({str(self.path)!r})"

    def path_for(self, name: str | os.PathLike) -> Path:
        """The path of output ``name`` inside the run directory (parent folders created).

        ``name`` is relative (e.g. ``"animation.glb"``, ``"frames/frame_0000.obj"``); a name
        that would leave the run directory raises ValueError.
        """
        rel = Path(name)
        if rel.is_absolute() or ".." in rel.parts:
            raise ValueError(
                f"run directory outputs must be relative names inside it, got {name!r}"
            )
        out = self.path / rel
        with storage_errors(out.parent):
            out.parent.mkdir(parents=True, exist_ok=True)
        return out

    @property
    def config_path(self) -> Path:
        """``config.json`` in the run directory."""
        return self.path / CONFIG_NAME

    @property
    def metrics_path(self) -> Path:
        """``metrics.json`` in the run directory."""
        return self.path / METRICS_NAME

    @property
    def log_path(self) -> Path:
        """``run.log`` in the run directory."""
        return self.path / LOG_NAME

    def save_config(self, cfg: Any) -> Path:
        """Write the resolved config dataclass ``cfg`` to ``config.json`` (atomic)."""
        return save_config(cfg, self.config_path)

    def write_metrics(self, metrics: dict[str, Any]) -> Path:
        """Write ``metrics`` (JSON-ready values; tensors of one value allowed) to ``metrics.json`` atomically.

        Each call replaces the whole file, so call it with everything measured so far.
        """
        return write_json(self.metrics_path, _json_ready(metrics))

    def log_handler(self, level: int = logging.INFO) -> logging.Handler:
        """A logging handler appending to ``run.log`` (attach it to any logger)."""
        with storage_errors(self.log_path):
            handler = logging.FileHandler(self.log_path, mode="a", encoding="utf-8")
        handler.setLevel(level)
        handler.setFormatter(logging.Formatter(_LOG_FORMAT))
        return handler

    def claim(self, wait_seconds: float = 0.0) -> contextlib.AbstractContextManager[None]:
        """Hold the folder for this process within the block (see the module's docstring).

        ``wait_seconds``: how long to wait for another holder to end before
        :class:`~textmesh4d.errors.RunInUseError`.
        """
        return hold(
            self.path,
            wait_seconds,
            lambda: (
                f"{self.path} is being written by another process{self._holder()}; "
                "wait for it to end (or stop it) and run the command again"
            ),
        )

    def _holder(self) -> str:
        """`` (pid N)`` from progress.json when the file names one, else nothing."""
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            pid = json.loads((self.path / PROGRESS_NAME).read_text())["pid"]
            return f" (pid {int(pid)})"
        return ""

    @contextlib.contextmanager
    def logging(
        self, logger: str = "textmesh4d", level: int = logging.INFO
    ) -> Iterator[logging.Logger]:
        """Within the block, records of ``logger`` (and its children) also go to ``run.log``.

        The logger's level is lowered to ``level`` for the block when it was higher (or unset),
        and restored afterwards with the handler removed.
        """
        log = logging.getLogger(logger)
        handler = self.log_handler(level)
        old_level = log.level
        log.addHandler(handler)
        if log.level == logging.NOTSET or log.level > level:
            log.setLevel(level)
        try:
            yield log
        finally:
            log.removeHandler(handler)
            log.setLevel(old_level)
            handler.close()


def _json_ready(value: Any) -> Any:
    """Tensors and numpy scalars/arrays → Python numbers and lists; Paths → strings."""
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    tolist = getattr(value, "tolist", None)
    if callable(tolist) and not isinstance(value, (str, bytes)):
        return tolist()
    return value
