"""Where a batch keeps its results: a local folder, or an object store through fsspec.

``--out`` is a local folder (every node reads and writes it at the same path: a shared disk)
or a URL of any fsspec file system: ``s3://bucket/prefix`` (s3fs), ``gs://bucket/prefix``
(gcsfs), ``abfs://…``. Credentials and endpoints come from each file system's own standard
environment (for S3: ``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_ENDPOINT_URL``,
``AWS_PROFILE``), never from a flag.

With a URL, the driver keeps a small local view of the batch (the manifest and each job's
``config.json`` / ``attempt.json`` / ``metrics.json``) and writes the manifest back to the URL; each job runs in
a scratch folder on its node (:func:`scratch_run`): it downloads what the URL holds of its run
(so a retried task resumes from the last uploaded checkpoint), uploads its checkpoint as soon
as the pipeline writes one, and uploads the whole run directory when it ends, ``metrics.json``
last (a run the URL shows finished is complete there).

Example::

    store = open_store("s3://my-bucket/runs/batch")
    store.check_writable()                      # StorageError in one line, before any job
    store.put_file("/tmp/view/manifest.jsonl", "manifest.jsonl")
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import logging
import os
import shutil
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

from textmesh4d.batch.jobs import says_finished
from textmesh4d.batch.manifest import ATTEMPT_NAME
from textmesh4d.errors import ConfigError, StorageError
from textmesh4d.rundir import hold

log = logging.getLogger(__name__)

RUN_STATE_FILES = ("config.json", "metrics.json", "run.log", "checkpoints/latest.pt")
"""What a job downloads of its run before it starts: enough to resume it."""
CHECKPOINT_FILES = ("checkpoints/latest.pt", "config.json", "metrics.json")
"""What a job uploads whenever its checkpoint changes (metrics.json last: the driver sees the
job move by it; never one that says finished, which only the run's final upload sends)."""
UPLOAD_POLL_SECONDS = 0.2
"""Seconds between a job's looks at its checkpoint's modification time."""
UPLOAD_RETRY_SECONDS = 1.0
"""Wait after a failed upload before the next try; it doubles with each failure in a row."""
UPLOAD_RETRY_MAX_SECONDS = 60.0
"""The longest wait between two tries of an upload."""
FINAL_UPLOAD_TRIES = 6
"""Tries of a job's final upload (1 + 2 + 4 + 8 + 16 s of waits between them by default)
before its StorageError ends the job."""


def is_remote(uri: str | os.PathLike) -> bool:
    """Whether ``uri`` is a URL (``scheme://…``) other than ``file://``."""
    text = str(uri)
    return "://" in text and not text.startswith("file://")


def local_path(uri: str | os.PathLike) -> Path:
    """The folder of a local ``uri`` (a path or ``file://`` URL)."""
    text = str(uri)
    return Path(text[len("file://") :] if text.startswith("file://") else text)


def check_uri(uri: str) -> None:
    """ConfigError in one line for a URL whose file system is unknown or not installed."""
    if not is_remote(uri):
        return
    scheme = uri.split("://", 1)[0]
    try:
        import fsspec
    except ImportError:
        raise ConfigError(
            f"--out {uri}: object storage needs fsspec (pip install 'textmesh4d[batch]')"
        ) from None
    try:
        fsspec.get_filesystem_class(scheme)
    except ValueError:
        raise ConfigError(f"--out {uri}: unknown storage scheme {scheme!r}") from None
    except ImportError as exc:
        raise ConfigError(f"--out {uri}: {exc}") from None


def storage_error(exc: BaseException, url: str, action: str = "write") -> StorageError:
    """One line for a failed object-store call: missing bucket, no credentials, no permission."""
    name = type(exc).__name__
    text = str(exc).splitlines()[0] if str(exc) else name
    if name in ("NoCredentialsError", "PartialCredentialsError") or "credentials" in text.lower():
        why = "no credentials (set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, or the store's own)"
    elif isinstance(exc, PermissionError) or "AccessDenied" in text or "Forbidden" in text:
        why = f"no permission to {action} there"
    elif isinstance(exc, FileNotFoundError) and ("bucket" in text.lower() or action == "write"):
        why = "the bucket does not exist"
    elif isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
        why = "no space left on the store"
    else:
        why = f"{name}: {text}"
    return StorageError(f"cannot {action} {url}: {why}")


class Store:
    """The batch's results at ``uri``: paths relative to it, read and written there."""

    def __init__(self, uri: str) -> None:
        check_uri(uri)
        self.uri = uri.rstrip("/")
        self.remote = is_remote(uri)
        if self.remote:
            import fsspec

            self.fs, self.root = fsspec.core.url_to_fs(self.uri)
            self.root = self.root.rstrip("/")
        else:
            self.fs, self.root = None, str(local_path(uri))

    def url(self, rel: str = "") -> str:
        """The URL (or local path) of ``rel``."""
        return f"{self.uri}/{rel}" if rel else self.uri

    def _key(self, rel: str) -> str:
        return f"{self.root}/{rel}" if rel else self.root

    def _call(self, action: str, rel: str, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except StorageError:
            raise
        except Exception as exc:  # the store's own errors become one line
            raise storage_error(exc, self.url(rel), action) from None

    def check_writable(self) -> None:
        """Write and delete a small object at the URL: StorageError naming what is wrong."""
        if not self.remote:
            return
        rel = f".textmesh4d-probe-{uuid.uuid4().hex[:12]}"
        # the message names the URL, not the probe's own key
        self._call("write", "", self.fs.pipe_file, self._key(rel), b"probe")
        self._call("write", "", self.fs.rm_file, self._key(rel))

    def files(self, rel: str = "") -> set[str]:
        """Every file under ``rel`` of a URL, as paths relative to it (empty when none)."""
        try:
            found = self.fs.find(self._key(rel))
        except FileNotFoundError:
            return set()
        except Exception as exc:
            raise storage_error(exc, self.url(rel), "read") from None
        cut = len(self.root) + 1
        return {p[cut:] for p in found if p.startswith(self.root + "/")}

    def get_file(self, rel: str, local: str | os.PathLike) -> bool:
        """Download ``rel`` to ``local`` (False when the URL has no such file; an unchanged
        local copy is left as it is)."""
        Path(local).parent.mkdir(parents=True, exist_ok=True)
        try:
            data = self.fs.cat_file(self._key(rel))
        except FileNotFoundError:
            return False
        except Exception as exc:
            raise storage_error(exc, self.url(rel), "read") from None
        from textmesh4d.fileio import write_bytes

        with contextlib.suppress(OSError):
            if Path(local).read_bytes() == data:
                return True  # unchanged: its modification time still says when it last moved
        write_bytes(local, data)
        return True

    def put_file(self, local: str | os.PathLike, rel: str) -> None:
        """Upload the file ``local`` to ``rel`` (a single PUT: readers see it whole or not)."""
        data = Path(local).read_bytes()
        self._call("write", rel, self.fs.pipe_file, self._key(rel), data)

    def rm(self, rel: str) -> None:
        """Delete ``rel`` if it exists."""
        with contextlib.suppress(FileNotFoundError):
            self._call("write", rel, self.fs.rm_file, self._key(rel))

    def upload_run(self, local: str | os.PathLike, rel: str) -> None:
        """Upload every file of the run directory ``local`` to ``rel``, ``metrics.json`` last."""
        local = Path(local)
        paths = sorted(p for p in local.rglob("*") if p.is_file() and not _is_temporary(p))
        paths.sort(key=lambda p: p.name == "metrics.json")
        for path in paths:
            self.put_file(path, f"{rel}/{path.relative_to(local).as_posix()}")


def _is_temporary(path: Path) -> bool:
    # an atomic write's temporary file (fileio.atomic_path) or its folder's
    return any(part.startswith(".") and ".tmp" in part for part in path.parts[-2:])


def open_store(uri: str | os.PathLike) -> Store:
    """The :class:`Store` of a local folder or URL (ConfigError for an unknown scheme)."""
    return Store(str(uri))


def split_run_url(run_url: str) -> tuple[Store, str]:
    """``s3://b/batch/job`` → (the store of ``s3://b/batch``, ``job``)."""
    parent, name = run_url.rstrip("/").rsplit("/", 1)
    return open_store(parent), name


class BatchView:
    """The batch directory as the driver reads it: the local folder itself, or a local view
    of a URL's manifest and each job's config.json, attempt.json and metrics.json
    (:meth:`pull`)."""

    def __init__(self, store: Store, path: Path) -> None:
        self.store, self.path = store, path
        self._pulled = 0.0

    def pull(self, names: list[str], *, every: float = 0.0) -> None:
        """Download the runs' state files (remote only; at most once per ``every`` seconds)."""
        if not self.store.remote or time.monotonic() - self._pulled < every:
            return
        self._pulled = time.monotonic()
        for name in names:
            for file in ("config.json", ATTEMPT_NAME, "metrics.json"):
                if not self.store.get_file(f"{name}/{file}", self.path / name / file):
                    (self.path / name / file).unlink(missing_ok=True)

    def target(self, name: str) -> str:
        """Where the task of job ``name`` runs: its folder, or its URL."""
        return self.store.url(name) if self.store.remote else str(self.path / name)

    def write_manifest(self, entries: list) -> None:
        """Replace the manifest with ``entries`` (ManifestEntry): the view's, then the URL's."""
        from textmesh4d.batch.manifest import MANIFEST_NAME, manifest_path, write_manifest

        write_manifest(self.path, entries)
        if self.store.remote:
            self.store.put_file(manifest_path(self.path), MANIFEST_NAME)

    def forget(self, name: str) -> None:
        """Remove what makes a run resumable or finished (``--force``)."""
        for file in ("config.json", "metrics.json", "checkpoints/latest.pt"):
            (self.path / name / file).unlink(missing_ok=True)
            if self.store.remote:
                self.store.rm(f"{name}/{file}")


def _retry_wait(failures: int) -> float:
    """Seconds to wait after ``failures`` failed uploads in a row."""
    return min(UPLOAD_RETRY_SECONDS * 2 ** min(failures - 1, 30), UPLOAD_RETRY_MAX_SECONDS)


class _CheckpointUploader(threading.Thread):
    """Uploads a run's checkpoint (with its config and metrics) whenever it changes.

    A failed upload is tried again after :func:`_retry_wait` (a newer checkpoint replaces the
    one that failed), so a store that is away for a while loses nothing; the job goes on
    meanwhile. ``error`` is the last failure while the newest checkpoint is not up."""

    def __init__(self, store: Store, rel: str, run_dir: Path) -> None:
        super().__init__(daemon=True, name="checkpoint-upload")
        self.store, self.rel, self.run_dir = store, rel, run_dir
        self.halt = threading.Event()
        self.error: BaseException | None = None
        self.failures = 0
        self.seen = self._stamp()

    def _stamp(self) -> int | None:
        try:
            return (self.run_dir / CHECKPOINT_FILES[0]).stat().st_mtime_ns
        except OSError:
            return None

    def run(self) -> None:
        while not self.halt.wait(
            _retry_wait(self.failures) if self.failures else UPLOAD_POLL_SECONDS
        ):
            self.upload_if_changed()

    def upload_if_changed(self) -> None:
        stamp = self._stamp()
        if stamp is None or stamp == self.seen:
            return
        try:
            for name in CHECKPOINT_FILES:
                path = self.run_dir / name
                if name == "metrics.json":
                    path = self._unfinished_metrics()
                if path is not None and path.is_file():
                    self.store.put_file(path, f"{self.rel}/{name}")
        except Exception as exc:  # tried again; reported if the job's end cannot upload either
            self.error, self.failures = exc, self.failures + 1
            log.warning(
                "checkpoint upload failed (%s); trying again in %.3g s",
                exc,
                _retry_wait(self.failures),
            )
            return
        self.seen, self.error, self.failures = stamp, None, 0

    def _unfinished_metrics(self) -> Path | None:
        """A copy of metrics.json beside the run directory, None once it says finished: the
        URL shows a run finished only when everything else of it is there."""
        copy = self.run_dir.with_name(".metrics-upload.json")
        try:
            shutil.copyfile(self.run_dir / "metrics.json", copy)  # the pipeline replaces it
        except OSError:
            return None
        return None if says_finished(copy) else copy


def _upload_with_retries(store: Store, run_dir: Path, rel: str) -> None:
    """``store.upload_run`` tried :data:`FINAL_UPLOAD_TRIES` times; the last failure raised."""
    for attempt in range(1, FINAL_UPLOAD_TRIES + 1):
        try:
            store.upload_run(run_dir, rel)
            return
        except StorageError as exc:
            if attempt == FINAL_UPLOAD_TRIES:
                raise
            log.warning(
                "upload of the run failed (%s); trying again in %.3g s", exc, _retry_wait(attempt)
            )
            time.sleep(_retry_wait(attempt))


def scratch_folder(run_url: str) -> Path:
    """``TMP/textmesh4d-job-<hash of the URL>``: the scratch folder of the run at ``run_url``."""
    # one folder per run URL: a task killed with its worker leaves its copy behind, and the
    # job's next attempt on this node replaces it instead of leaving another
    digest = hashlib.sha256(run_url.encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"textmesh4d-job-{digest}"


def scratch_lock(run_url: str) -> Path:
    """``TMP/textmesh4d-job-<hash>.lock``: the file a task running the job at ``run_url`` on
    this node holds (:func:`~textmesh4d.rundir.hold`)."""
    scratch = scratch_folder(run_url)
    return scratch.with_name(scratch.name + ".lock")


@contextlib.contextmanager
def scratch_run(
    run_url: str, wait_seconds: float = 0.0
) -> Iterator[tuple[Path, _CheckpointUploader]]:
    """A local scratch copy of the run at ``run_url`` for one task.

    Downloads what the URL holds of the run (config, metrics, log, last checkpoint), uploads
    each new checkpoint while the block runs, and on leaving (success or failure) uploads the
    run directory, then removes the scratch folder (``TMP/textmesh4d-job-<hash of the URL>``,
    so one job has one on a node). A failed upload is tried again (``UPLOAD_RETRY_SECONDS``,
    doubling); the final one's StorageError, after ``FINAL_UPLOAD_TRIES``, fails the job, whose
    last checkpoint that reached the store stays there to resume from. The folder is held
    (``TMP/textmesh4d-job-<hash>.lock``, :func:`~textmesh4d.rundir.hold`): a task of a killed
    driver still running the job on this node is waited for up to ``wait_seconds``, then
    RunInUseError; one on another node is not seen.
    """
    store, rel = split_run_url(run_url)
    scratch, lock = scratch_folder(run_url), scratch_lock(run_url)
    busy = f"{run_url} is being run by another task on this node; run the command again once it has ended"
    with hold(lock, wait_seconds, lambda: busy):
        shutil.rmtree(scratch, ignore_errors=True)
        scratch.mkdir(parents=True)
        run_dir = scratch / rel
        try:
            for name in RUN_STATE_FILES:
                store.get_file(f"{rel}/{name}", run_dir / name)
            uploader = _CheckpointUploader(store, rel, run_dir)
            uploader.start()
            try:
                yield run_dir, uploader
            finally:
                uploader.halt.set()
                uploader.join()
            if run_dir.is_dir():  # the whole run, the newest checkpoint with it
                _upload_with_retries(store, run_dir, rel)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)


@contextlib.contextmanager
def pulled(uri: str, *, manifest_only: bool = False) -> Iterator[tuple[Path, set[str] | None]]:
    """A local folder to read the batch (or run) at ``uri`` from, and the files the URL holds.

    A local ``uri`` is its own folder (files: None, read the disk). For a URL: a temporary
    folder with its manifest and, unless ``manifest_only``, every run's ``config.json`` and
    ``metrics.json``, and the set of every file at the URL (relative paths).
    """
    store = open_store(uri)
    if not store.remote:
        yield local_path(uri), None
        return
    view = Path(tempfile.mkdtemp(prefix="textmesh4d-view-"))
    try:
        files = store.files()
        if not files:
            raise ConfigError(f"{store.uri} holds nothing: neither a batch nor a run directory")
        wanted = {"manifest.jsonl"}
        if not manifest_only:
            names = ("metrics.json", "config.json")
            wanted |= {f for f in files if f.count("/") <= 1 and f.rsplit("/", 1)[-1] in names}
        for rel in sorted(files):
            if rel in wanted:
                store.get_file(rel, view / rel)
        yield view, files
    finally:
        shutil.rmtree(view, ignore_errors=True)
