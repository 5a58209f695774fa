"""The project's exception types.

Every error a user can cause (a bad file, a bad option, a missing model) is raised as one
of these, with a one-line message; the CLI prints that line and exits non-zero, without a
traceback from inside a library.
"""

from __future__ import annotations


class TextMesh4DError(Exception):
    """Base class of every error textmesh4d reports to a user."""

    exit_code: int = 2


class MeshError(TextMesh4DError):
    """A mesh file is missing, unreadable or unusable."""


class ConfigError(TextMesh4DError):
    """A configuration key or value is unknown or out of range."""


class ModelNotAvailableError(TextMesh4DError):
    """Pretrained weights are not in the local cache and cannot be fetched."""


class ExportError(TextMesh4DError):
    """A 4D mesh cannot be written or read back in the requested format."""


class OutputExistsError(TextMesh4DError):
    """An output path exists and ``force`` was not given."""


class ReferenceDataError(TextMesh4DError):
    """A folder of reference frames or its cameras file is malformed."""


class RenderError(TextMesh4DError):
    """Inputs to the renderer are inconsistent (shapes, devices, dtypes)."""


class RunStopped(TextMesh4DError):
    """A run stopped on request (its stop file) after writing a checkpoint; resume continues it."""

    exit_code: int = 130


class StorageError(TextMesh4DError):
    """A write of a run failed for want of storage: no space left, a read-only file system,
    no permission, or an object store that refuses it (its bucket missing, no credentials).

    The message names the path (and the space it needed where known) and how to continue."""

    exit_code: int = 74  # EX_IOERR of sysexits.h


class RunInterrupted(TextMesh4DError):
    """A run was interrupted (Ctrl-C, SIGINT) between two checkpoints; resume continues it."""

    exit_code: int = 130


class RunInUseError(TextMesh4DError):
    """Another live process is writing the run directory (a second ``--resume`` of the same
    run, or a batch task of a killed driver that its cluster has not stopped yet)."""

    exit_code: int = 75  # EX_TEMPFAIL of sysexits.h: the same command later succeeds


class BlenderNotFoundError(ExportError):
    """The FBX and Alembic exports need Blender, and none was found or the one given is not one."""


class BlenderError(ExportError):
    """Blender (the child process writing or reading FBX, Alembic...) reported a failure."""


def is_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` is Ctrl-C: a KeyboardInterrupt, or the SystemError CPython raises when
    the interrupt lands inside a compiled call (a numba kernel "returned a result with an
    exception set"), which carries the KeyboardInterrupt as its cause."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, KeyboardInterrupt):
            return True
        if not isinstance(exc, SystemError):
            return False
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False
