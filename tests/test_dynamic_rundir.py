"""Run directories: overwrite protection, config and metrics files, the log, the claim."""

from __future__ import annotations

import json
import logging
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

import pytest
import torch

from textmesh4d.cli import main
from textmesh4d.config import load_config, param
from textmesh4d.errors import OutputExistsError, RunInUseError
from textmesh4d.rundir import RunDirectory


@dataclass
class _Cfg:
    steps: int = param(3, ge=0)
    """Steps."""
    name: str = "x"
    """A name."""


def test_refuses_non_empty_folder_without_force(tmp_path):
    run_path = tmp_path / "run"
    RunDirectory(run_path)  # created
    RunDirectory(run_path)  # existing but empty: fine
    (run_path / "old.txt").write_text("keep")
    with pytest.raises(OutputExistsError):
        RunDirectory(run_path)
    run = RunDirectory(run_path, force=True)
    assert (run.path / "old.txt").read_text() == "keep"  # force reuses, deletes nothing
    (tmp_path / "file").write_text("")
    with pytest.raises(OutputExistsError):
        RunDirectory(tmp_path / "file", force=True)


def test_config_round_trip_and_metrics(tmp_path):
    run = RunDirectory(tmp_path / "run")
    cfg = _Cfg(steps=7, name="demo")
    assert run.save_config(cfg) == run.path / "config.json"
    assert load_config(_Cfg, run.config_path) == cfg
    run.write_metrics(
        {"chamfer": torch.tensor(0.25), "per_frame": torch.tensor([1.0, 2.0]), "path": run.path}
    )
    data = json.loads(run.metrics_path.read_text())
    assert data == {"chamfer": 0.25, "per_frame": [1.0, 2.0], "path": str(run.path)}
    run.write_metrics({"chamfer": 0.5})  # replaces the whole file
    assert json.loads(run.metrics_path.read_text()) == {"chamfer": 0.5}
    assert [
        p.name for p in run.path.iterdir() if p.name.startswith(".")
    ] == []  # no temporaries left


def test_path_for_stays_inside(tmp_path):
    run = RunDirectory(tmp_path / "run")
    out = run.path_for("frames/frame_0000.obj")
    assert out == run.path / "frames" / "frame_0000.obj" and out.parent.is_dir()
    for bad in ("../escape.txt", str(tmp_path / "abs.txt")):
        with pytest.raises(ValueError):
            run.path_for(bad)


def test_logging_goes_to_run_log(tmp_path):
    run = RunDirectory(tmp_path / "run")
    logger = logging.getLogger("textmesh4d.test_rundir")
    with run.logging():
        logger.info("inside %d", 1)
    logger.info("outside")
    text = run.log_path.read_text()
    assert "inside 1" in text and "outside" not in text
    assert "textmesh4d.test_rundir" in text


HOLD = """
import sys, time
from pathlib import Path
from textmesh4d.rundir import RunDirectory
run = RunDirectory(sys.argv[1], force=True)
with run.claim():
    (run.path / "progress.json").write_text('{"pid": %d}' % __import__("os").getpid())
    Path(sys.argv[2]).write_text("held")
    time.sleep(float(sys.argv[3]))
    if sys.argv[4] == "finish":
        (run.path / "metrics.json").write_text('{"finished": true}')
Path(sys.argv[2] + "-released").write_text("released")
"""


def _holder(run_dir, tmp_path, seconds: float, then: str = "") -> subprocess.Popen:
    """A process that claims ``run_dir``, says so, holds it ``seconds`` and (``finish``)
    marks the run finished before it lets go."""
    ready = tmp_path / f"ready-{time.monotonic_ns()}"
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(run_dir), str(ready), str(seconds), then]
    )
    deadline = time.monotonic() + 60
    while not ready.exists():
        assert proc.poll() is None and time.monotonic() < deadline, "the holder did not start"
        time.sleep(0.02)
    return proc


def _released(tmp_path) -> bool:
    return any(tmp_path.glob("ready-*-released"))


def test_a_claimed_run_is_refused_to_a_second_process_until_its_holder_dies(tmp_path):
    run = RunDirectory(tmp_path / "run")
    proc = _holder(run.path, tmp_path, 600)
    try:
        with pytest.raises(RunInUseError, match=rf"another process \(pid {proc.pid}\); wait"):
            with run.claim():
                pass
        start = time.monotonic()
        with pytest.raises(RunInUseError):
            with run.claim(wait_seconds=0.5):
                pass
        assert time.monotonic() - start >= 0.5  # it waited before giving up
        proc.send_signal(signal.SIGKILL)  # the kernel drops the claim of a killed holder
        proc.wait()
        with run.claim(wait_seconds=30):
            with pytest.raises(RunInUseError):  # held by this process now, on another handle
                with run.claim():
                    pass
        with run.claim():  # and let go at the end of the block
            pass
    finally:
        proc.kill()
        proc.wait()


def test_a_claim_waits_for_a_holder_that_ends_within_the_wait(tmp_path):
    run = RunDirectory(tmp_path / "run")
    proc = _holder(run.path, tmp_path, 1.0)
    try:
        with run.claim(wait_seconds=60):
            assert _released(tmp_path)  # the holder had let go first
    finally:
        proc.kill()
        proc.wait()


def test_resume_of_a_run_another_process_writes_is_one_line_exit_75(tmp_path, capsys):
    run = RunDirectory(tmp_path / "run")
    (run.path / "config.json").write_text("{}")
    with run.claim():
        assert main(["generate", "--resume", str(run.path)]) == 75
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"error: {run.path} is being written by another process")


def test_a_batch_job_waits_for_a_killed_drivers_task_and_skips_what_it_finished(tmp_path):
    from textmesh4d.batch.driver import _run_job

    run_dir = tmp_path / "job"
    run_dir.mkdir()
    (run_dir / "config.json").write_text("{}")  # a started run, as the old task left it
    proc = _holder(run_dir, tmp_path, 600)
    try:
        held = _run_job({}, str(run_dir), {"node": "here"}, wait_seconds=0)
        assert held["status"] == "failed" and "being written by another process" in held["error"]
    finally:
        proc.kill()
        proc.wait()
    # the old task finishes the run while the new one waits: nothing is run again
    proc = _holder(run_dir, tmp_path, 1.0, "finish")
    try:
        result = _run_job({}, str(run_dir), {"node": "here"}, wait_seconds=60)
        assert _released(tmp_path) and result["status"] == "done", result
        assert json.loads((run_dir / "metrics.json").read_text()) == {"finished": True}
        assert not (run_dir / "attempt.json").exists()  # the old task's run: not this attempt's
    finally:
        proc.kill()
        proc.wait()
