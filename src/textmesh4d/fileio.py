"""Atomic writes and overwrite protection, used by every writer in the project.

This is the project's write seam: a write that fails for want of storage (no space left, a
quota, a file-size limit, a read-only file system, no permission) raises
:class:`~textmesh4d.errors.StorageError` with one line naming the path, the space it needed
where known and the space free there (:func:`storage_error`); the file it replaces is left as
it was.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import resource
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from textmesh4d.errors import OutputExistsError, StorageError

STORAGE_ERRNOS: dict[int, str] = {
    errno.ENOSPC: "no space left on the device",
    errno.EDQUOT: "the disk quota is exceeded",
    errno.EFBIG: "the file is larger than the size limit",
    errno.EROFS: "the file system is read-only",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
}
"""The errors of a write that are the storage's (errno → what the message says)."""
SHORT_WRITE_MARKERS = ("unexpected pos", "file write failed", "PytorchStreamWriter failed")
"""torch.save's C++ writer reports a write that stopped short (a full disk) as a RuntimeError
with one of these, without an errno."""


def _mib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def free_bytes(path: str | os.PathLike) -> int | None:
    """Bytes free to this user on the file system of ``path`` (its nearest existing parent)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return None


def storage_error(
    exc: BaseException, path: str | os.PathLike, needed: int | None = None
) -> StorageError | None:
    """The one-line StorageError for ``exc`` raised while writing ``path`` (None: not storage's).

    OSErrors are judged by their errno (:data:`STORAGE_ERRNOS`); torch's short-write
    RuntimeError by the free space (and the process's file-size limit, which it also hits).
    """
    if isinstance(exc, StorageError):
        return exc
    free = free_bytes(path)
    if isinstance(exc, OSError) and exc.errno in STORAGE_ERRNOS:
        why = STORAGE_ERRNOS[exc.errno]
    elif isinstance(exc, RuntimeError) and any(m in str(exc) for m in SHORT_WRITE_MARKERS):
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if free is not None and free < max(needed or 0, 2**20):
            why = "no space left on the device (the write stopped short)"
        elif limit != resource.RLIM_INFINITY:
            why = f"the write stopped short (a file-size limit of {_mib(limit)} applies)"
        else:
            why = "the write stopped short"
    else:
        return None
    parts = [f"cannot write {path}: {why}"]
    if why.startswith(("no space", "the disk quota", "the write", "the file is larger")):
        if needed is not None:  # space is what is missing: how much, and how much there is
            parts.append(f"it needs about {_mib(needed)}")
        if free is not None:  # when the write failed (a partial file may still hold some)
            parts.append(f"{_mib(free)} free there")
    return StorageError("; ".join(parts))


@contextlib.contextmanager
def storage_errors(path: str | os.PathLike, needed: int | None = None) -> Iterator[None]:
    """Within the block, a storage failure writing ``path`` becomes StorageError."""
    try:
        yield
    except (OSError, RuntimeError) as exc:
        translated = storage_error(exc, path, needed)
        if translated is None:
            raise
        raise translated from None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_writable(path: str | os.PathLike, force: bool = False) -> Path:
    """Return ``path`` as a Path; raise OutputExistsError if it exists and not ``force``."""
    path = Path(path)
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists; pass --force to overwrite it")
    return path


@contextlib.contextmanager
def atomic_path(
    path: str | os.PathLike, suffix: str | None = None, *, needed: int | None = None
) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it onto ``path``.

    The temporary file lives in the same folder, so the final ``os.replace`` is atomic: a
    reader sees either the old file or the complete new one, never a partial write. On an
    exception the temporary file is removed and ``path`` is left as it was; a storage failure
    (full, read-only, no permission) is raised as StorageError (``needed``: the bytes the
    write needs, for its message, where the caller knows them).
    """
    path = Path(path)
    with storage_errors(path, needed):
        path.parent.mkdir(parents=True, exist_ok=True)
        suffix = path.suffix if suffix is None else suffix
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{suffix}", dir=path.parent)
        os.close(fd)
        tmp_path = Path(tmp)
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp creates 0600; outputs get the usual mode
        try:
            yield tmp_path
            os.replace(tmp_path, path)
        finally:
            if tmp_path.exists():
                tmp_path.unlink()


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, force: bool = False) -> Iterator[Path]:
    """Yield a temporary folder next to ``path``; on success it replaces ``path``.

    An existing ``path`` is only replaced when ``force`` is set (checked before any work),
    and only after the new folder is complete.
    """
    path = check_writable(path, force)
    with storage_errors(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp creates 0700
        try:
            yield tmp
            if path.exists():
                old = path.with_name(f".{path.name}.old")
                if old.exists():
                    shutil.rmtree(old) if old.is_dir() else old.unlink()
                os.replace(path, old)
                os.replace(tmp, path)
                shutil.rmtree(old) if old.is_dir() else old.unlink()
            else:
                os.replace(tmp, path)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path, needed=len(data)) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    return write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=str) + "\n")


def write_with(
    path: str | os.PathLike, writer: Callable[[Path], None], *, needed: int | None = None
) -> Path:
    """Call ``writer(tmp_path)`` and move the result onto ``path`` atomically (``needed``: the
    bytes it writes, where known, for a StorageError's message)."""
    with atomic_path(path, needed=needed) as tmp:
        writer(tmp)
    return Path(path)
