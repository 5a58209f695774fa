"""Run directories: overwrite protection, config and metrics files, the log."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass

import pytest
import torch

from textmesh4d.config import load_config, param
from textmesh4d.errors import OutputExistsError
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
