"""A run's live progress file and its stop request, for anything watching a run from outside.

While a run executes, the pipeline rewrites ``RUN/progress.json`` atomically after every
optimization step and at every phase change::

    {"state": "running", "stage": "static", "phase": "neus", "step": 3, "total": 8,
     "losses": {"loss": 0.41, "eikonal": 0.02}, "elapsed_seconds": 12.5,
     "remaining_seconds": 4.1, "updated": 1766380000.0, "pid": 4242}

``state`` is ``running``, then ``done`` (finished), ``stopped`` (a stop request was honoured),
``interrupted`` (Ctrl-C / SIGINT: the stage, phase and step are where it stopped; the run
resumes from its last checkpoint, at or before that step) or ``failed`` (a write failed for
want of storage, where progress.json itself could still be written; ``--resume`` continues).
``elapsed_seconds`` is the run's wall time summed over resumes; ``remaining_seconds`` is the
current loop's estimate (its steps left times its mean step time in this execution; ``null``
before a step has been timed, and for phases without steps).

Creating the file ``RUN/stop`` asks the run to stop: after its next step the run writes a
checkpoint and raises :class:`~textmesh4d.errors.RunStopped`; ``--resume`` continues from there
(the stop file is removed when a run starts).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from textmesh4d.fileio import write_json

PROGRESS_NAME = "progress.json"
"""File name of the live progress inside a run directory."""
STOP_NAME = "stop"
"""File whose presence asks a run to stop after its next step."""


class RunProgress:
    """Writes ``progress.json`` of one execution of a run and reads its stop request."""

    def __init__(self, run_dir: str | os.PathLike) -> None:
        self.path = Path(run_dir) / PROGRESS_NAME
        self.stop_path = Path(run_dir) / STOP_NAME
        self._loop: tuple[str, str] | None = None
        self._loop_start = 0.0
        self._loop_first_step = 0
        self.last: dict[str, Any] | None = None
        """What the last :meth:`report` wrote."""

    def clear_stop(self) -> None:
        """Forget a stop request left from an earlier execution."""
        self.stop_path.unlink(missing_ok=True)

    def stop_requested(self) -> bool:
        """Whether ``RUN/stop`` exists."""
        return self.stop_path.exists()

    def report(
        self,
        stage: str,
        phase: str,
        step: int,
        total: int,
        losses: dict[str, float],
        elapsed: float,
        state: str = "running",
    ) -> None:
        """Rewrite the progress file: ``step`` of ``total`` steps done in ``stage``/``phase``."""
        now = time.perf_counter()
        if self._loop != (stage, phase):
            self._loop, self._loop_start, self._loop_first_step = (stage, phase), now, step
        done = step - self._loop_first_step
        remaining = None
        if total > 0 and done > 0:
            remaining = (total - step) * (now - self._loop_start) / done
        self.last = {
            "state": state,
            "stage": stage,
            "phase": phase,
            "step": int(step),
            "total": int(total),
            "losses": {k: float(v) for k, v in losses.items()},
            "elapsed_seconds": float(elapsed),
            "remaining_seconds": remaining,
            "updated": time.time(),
            "pid": os.getpid(),
        }
        write_json(self.path, self.last)

    def mark(self, state: str) -> dict[str, Any] | None:
        """Rewrite the last report with ``state`` (e.g. ``interrupted``); returns it (None
        when nothing was reported yet)."""
        if self.last is None:
            return None
        self.last = {**self.last, "state": state, "remaining_seconds": None, "updated": time.time()}
        write_json(self.path, self.last)
        return self.last


def read_progress(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """``RUN/progress.json`` as a dict, or None when it is missing or unreadable."""
    try:
        return json.loads((Path(run_dir) / PROGRESS_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
