"""The web app's job queue: each run in its own worker process, a few at a time per device.

A job is one ``textmesh4d generate|animate ...`` command line run as a separate process
(``python -m textmesh4d``), so an exception, a crash or an out-of-memory kill in a run ends
that process only and never the web server. Jobs wait in one first-in first-out queue and
start while fewer than ``jobs_per_device`` jobs run on their device. The worker's output goes
to ``RUN/app.log``; the job's status, times and error line to ``RUN/app.json``.

Stop: a running job gets the pipeline's stop file (``RUN/stop``; textmesh4d/progress.py) and
stops after its next step with a checkpoint; one still loading its priors (no progress
written yet) is terminated; a queued one leaves the queue.
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from textmesh4d.app.runs import WORKER_LOG_NAME, obj_zip, write_job
from textmesh4d.errors import RunStopped
from textmesh4d.progress import PROGRESS_NAME, STOP_NAME

STATES = ("queued", "running", "done", "failed", "stopped")
"""A job's states in order (the last three are final)."""


def worker_command() -> list[str]:
    """``python -m textmesh4d`` with this interpreter."""
    return [sys.executable, "-m", "textmesh4d"]


@dataclass
class Job:
    """One queued or finished run of the app."""

    id: str
    """Short id (its order of submission)."""
    run_dir: Path
    """The run directory the job writes."""
    argv: list[str]
    """Arguments after ``textmesh4d`` (e.g. ``generate PROMPT --out RUN ...``)."""
    device: str
    """Device the run uses (``cpu``, ``cuda``, ``cuda:1``); the queue's unit of concurrency."""
    status: str = "queued"
    """One of :data:`STATES`."""
    error: str | None = None
    """The failure's (or stop's) one-line message."""
    returncode: int | None = None
    """The worker's exit status (negative: killed by that signal)."""
    started: float | None = None
    """When the worker started (seconds since the epoch)."""
    finished: float | None = None
    """When the worker ended."""
    process: subprocess.Popen | None = field(default=None, repr=False)
    """The worker process while it runs."""
    stop_requested: bool = False
    """Stop was asked for (a non-zero exit then reads as stopped, not failed)."""
    log_offset: int = 0
    """Size of ``app.log`` when the worker started (earlier jobs of the run wrote the rest)."""

    @property
    def final(self) -> bool:
        return self.status in ("done", "failed", "stopped")


def error_line(log: Path, returncode: int, offset: int = 0) -> str:
    """The one-line reason a worker ended with ``returncode``, from its log after ``offset`` bytes."""
    try:
        with open(log, "rb") as fh:
            fh.seek(offset)
            text = fh.read().decode("utf-8", errors="replace")
    except OSError:
        text = ""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    said = [ln[len("error: ") :] for ln in lines if ln.startswith("error: ")]
    if said:
        return said[-1]
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f"signal {-returncode}"
        hint = " (out of memory?)" if name == "SIGKILL" else ""
        return f"the worker process was killed by {name}{hint}; see {log}"
    last = lines[-1] if lines else "no output"
    return f"the worker process exited with code {returncode} ({last}); see {log}"


class JobQueue:
    """Runs submitted jobs in worker processes, ``jobs_per_device`` at a time per device."""

    def __init__(
        self,
        jobs_per_device: int = 1,
        *,
        command: Sequence[str] | None = None,
        poll_seconds: float = 0.2,
    ) -> None:
        self.jobs_per_device = jobs_per_device
        self.command = list(command) if command is not None else worker_command()
        self.poll_seconds = poll_seconds
        self._jobs: dict[str, Job] = {}
        self._lock = threading.RLock()
        self._ids = itertools.count(1)
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="textmesh4d-jobs", daemon=True)
        self._thread.start()

    # ----------------------------------------------------------------- asking
    def submit(self, run_dir: str | Path, argv: Sequence[str], device: str, kind: str) -> Job:
        """Queue a job writing ``run_dir`` (created here, with its ``app.json``)."""
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        with self._lock:
            job = Job(f"{next(self._ids)}", run_dir, list(argv), device)
            write_job(run_dir, kind=kind, status="queued", device=device, queued=time.time())
            self._jobs[job.id] = job
        self._schedule()
        return job

    def get(self, job_id: str) -> Job | None:
        with self._lock:
            return self._jobs.get(job_id)

    def position(self, job_id: str) -> int | None:
        """1-based place of a queued job among the queued jobs of its device (None: not queued)."""
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None or job.status != "queued":
                return None
            waiting = [j for j in self._jobs.values() if j.status == "queued"]
            same = [j.id for j in waiting if j.device == job.device]
            return same.index(job_id) + 1

    def live_runs(self) -> set[str]:
        """Names of the run directories of queued and running jobs."""
        with self._lock:
            return {j.run_dir.name for j in self._jobs.values() if not j.final}

    def job_for(self, run_dir: Path) -> Job | None:
        """The newest job of ``run_dir``."""
        with self._lock:
            jobs = [j for j in self._jobs.values() if j.run_dir.resolve() == run_dir.resolve()]
            return jobs[-1] if jobs else None

    def stop(self, job_id: str) -> str:
        """Stop a job: leave the queue, or stop after the next step; returns what was done."""
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None or job.final:
                return "nothing to stop"
            if job.status == "queued":
                self._end(job, "stopped", "removed from the queue before it started")
                return "removed from the queue"
            assert job.process is not None
            job.stop_requested = True
            progress = job.run_dir / PROGRESS_NAME
            if progress.is_file() and progress.stat().st_mtime >= (job.started or 0.0):
                (job.run_dir / STOP_NAME).touch()
                return "stopping after the next step"
            job.process.terminate()  # still loading its priors: nothing to keep yet
            return "terminated while loading"

    def close(self, wait_seconds: float = 10.0) -> None:
        """Ask running jobs to stop (checkpoints kept), wait a little, then end them."""
        self._closed.set()
        with self._lock:
            for job in self._jobs.values():
                if job.status == "queued":
                    self._end(job, "stopped", "the app stopped before the job started")
            running = [j for j in self._jobs.values() if j.status == "running"]
            for job in running:
                job.stop_requested = True
                (job.run_dir / STOP_NAME).touch()
        deadline = time.monotonic() + wait_seconds
        for job in running:
            assert job.process is not None
            try:
                job.process.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                job.process.kill()
                job.process.wait()
        self._tick()
        self._thread.join(timeout=5)

    # ----------------------------------------------------------------- running
    def _loop(self) -> None:
        while not self._closed.wait(self.poll_seconds):
            self._tick()

    def _tick(self) -> None:
        with self._lock:
            for job in list(self._jobs.values()):
                if job.status == "running" and job.process is not None:
                    code = job.process.poll()
                    if code is not None:
                        self._finish(job, code)
        self._schedule()

    def _schedule(self) -> None:
        if self._closed.is_set():
            return
        with self._lock:
            busy: dict[str, int] = {}
            for job in self._jobs.values():
                if job.status == "running":
                    busy[job.device] = busy.get(job.device, 0) + 1
            for job in self._jobs.values():
                if job.status == "queued" and busy.get(job.device, 0) < self.jobs_per_device:
                    self._start(job)
                    busy[job.device] = busy.get(job.device, 0) + 1

    def _start(self, job: Job) -> None:
        import textmesh4d

        env = dict(os.environ, PYTHONUNBUFFERED="1")
        # the worker imports this same package, installed or not
        package_root = str(Path(textmesh4d.__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join(
            [package_root, *filter(None, [os.environ.get("PYTHONPATH")])]
        )
        (job.run_dir / STOP_NAME).unlink(missing_ok=True)
        log = open(job.run_dir / WORKER_LOG_NAME, "ab")  # noqa: SIM115 (the child holds it)
        job.log_offset = log.tell()
        try:
            job.process = subprocess.Popen(
                [*self.command, *job.argv],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,  # a Ctrl-C in the app's terminal is the app's to handle
            )
        except OSError as exc:
            log.close()
            self._end(job, "failed", f"cannot start the worker process: {exc}")
            return
        log.close()
        job.status, job.started = "running", time.time()
        write_job(job.run_dir, status="running", started=job.started, pid=job.process.pid)

    def _finish(self, job: Job, code: int) -> None:
        job.returncode = code
        if code == 0:
            obj_zip(job.run_dir)  # the OBJ sequence download, made once here
            self._end(job, "done", None)
            return
        reason = error_line(job.run_dir / WORKER_LOG_NAME, code, job.log_offset)
        if code == RunStopped.exit_code:
            self._end(job, "stopped", reason)
        elif job.stop_requested:
            # ended before it reached a step (still loading, or the app closing)
            self._end(job, "stopped", "ended before its next step; the last checkpoint is kept")
        else:
            self._end(job, "failed", reason)

    def _end(self, job: Job, status: str, error: str | None) -> None:
        job.status, job.error, job.finished, job.process = status, error, time.time(), None
        (job.run_dir / STOP_NAME).unlink(missing_ok=True)
        write_job(
            job.run_dir,
            status=status,
            error=error,
            returncode=job.returncode,
            finished=job.finished,
        )
