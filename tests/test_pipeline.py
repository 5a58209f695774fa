"""The whole pipeline on the CPU with tiny random priors: outputs, config handling, kill and resume."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from textmesh4d.cli import main
from textmesh4d.config import load_config
from textmesh4d.errors import ConfigError, ModelNotAvailableError
from textmesh4d.export import read_sequence
from textmesh4d.geometry.mesh import load_mesh
from textmesh4d.pipeline import (
    CHECKPOINT_NAME,
    RESULT_NAME,
    PipelineConfig,
    generate,
    resolve_config,
    resume,
)

PROMPT = "a corgi wagging its tail"
OVERRIDES = ["dynamic.steps=10", "threads=1"]
SRC = Path(__file__).resolve().parents[1] / "src"
ASSETS = SRC / "textmesh4d" / "assets"


def _same_results(a: Path, b: Path) -> None:
    left, right = load_file(a / RESULT_NAME), load_file(b / RESULT_NAME)
    assert left.keys() == right.keys()
    for key in left:
        assert torch.equal(left[key], right[key]), key


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("runs") / "whole"
    cfg = resolve_config("cpu-tiny", prompt=PROMPT, overrides=OVERRIDES)
    start = time.perf_counter()
    result = generate(cfg, out, progress=False)
    return result, time.perf_counter() - start


def test_generate_cpu_tiny_writes_every_export_and_the_metrics(finished):
    # no speed bound (benchmarks/ measure speed; a loaded machine is slow): `seconds` only
    # bounds the stage times the run books
    result, seconds = finished
    run = result.run_dir
    for fmt in ("glb", "usd", "obj", "mp4", "gif", "png"):
        assert result.exports[fmt].exists(), fmt
    frames = result.frames
    assert frames.shape == (4, result.mesh.num_vertices, 3)
    # the exports hold the animation that was computed
    back = read_sequence(result.exports["glb"])
    assert back.frames.shape == frames.shape
    assert torch.allclose(back.frames, frames, atol=1e-5)
    obj = read_sequence(result.exports["obj"])
    assert obj.num_frames == 4
    assert result.mesh.texture is not None and result.mesh.uvs is not None
    assert (run / "canonical.glb").exists()
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["finished"] and metrics["priors"]["random_weights"] is True
    assert "random weights" in metrics["priors"]["note"]
    assert len(metrics["loss_curves"]["static/neus/loss"]) == 8
    assert len(metrics["loss_curves"]["static/refine/dof"]) == 4
    assert len(metrics["loss_curves"]["dynamic/total"]) == 10
    wall = metrics["wall_time_seconds"]
    assert set(wall) >= {"setup", "static", "dynamic", "export"}
    # each stage's time is booked to it: the exports (video, GIF, sheet) are not under "done"
    assert wall.get("done", 0.0) < 0.1 * wall["export"]
    assert sum(wall.values()) <= seconds
    assert metrics["peak_memory"]["cpu_max_rss_bytes"] > 0
    assert metrics["geometry"]["num_frames"] == 4
    assert metrics["clip"]["clip_score"] is None and "models download" in metrics["clip"]["reason"]
    assert "RANDOM weights" in (run / "run.log").read_text()
    assert sorted(p.name for p in (run / "previews").iterdir())[:1] == ["dynamic_000004.png"]
    # the resolved config is what the run did, and what --resume reads
    assert load_config(PipelineConfig, run / "config.json") == resolve_config(
        "cpu-tiny", prompt=PROMPT, overrides=OVERRIDES
    )
    assert torch.load(run / CHECKPOINT_NAME, weights_only=True)["stage"] == "done"


def test_sigkill_half_way_then_resume_equals_the_uninterrupted_run(finished, tmp_path):
    whole, _ = finished
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    sets = [arg for o in OVERRIDES for arg in ("--set", o)]
    cmd = [
        sys.executable,
        "-m",
        "textmesh4d",
        "generate",
        PROMPT,
        "--preset",
        "cpu-tiny",
        "--out",
        str(out),
        "--quiet",
        *sets,
    ]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen = None
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        metrics = out / "metrics.json"  # replaced atomically at every checkpoint
        if metrics.exists():
            data = json.loads(metrics.read_text())
            if (
                data["stage"] == "dynamic"
                and len(data["loss_curves"].get("dynamic/total", [])) >= 4
            ):
                seen = data
                break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate()
    assert seen is not None, err.decode()[-2000:]
    assert proc.returncode == -signal.SIGKILL
    assert not (out / RESULT_NAME).exists()
    resumed = resume(out, progress=False)
    _same_results(whole.run_dir, out)
    assert torch.equal(resumed.frames, whole.frames)
    a = json.loads((whole.run_dir / "metrics.json").read_text())["loss_curves"]
    b = json.loads((out / "metrics.json").read_text())["loss_curves"]
    assert a == b


@pytest.mark.parametrize("stage", ["export", "done"])
def test_a_resume_after_the_dynamic_stage_keeps_its_loss_curves(finished, tmp_path, stage):
    """A run stopped once its dynamic stage ended (checkpoint at ``export``), or a finished
    one resumed (``done``), writes the same loss curves as the uninterrupted run."""
    whole, _ = finished
    out = tmp_path / stage
    shutil.copytree(whole.run_dir, out)
    checkpoint = torch.load(out / CHECKPOINT_NAME, weights_only=True)
    assert checkpoint["stage"] == "done"
    checkpoint["stage"] = stage
    torch.save(checkpoint, out / CHECKPOINT_NAME)
    resume(out, progress=False)
    a = json.loads((whole.run_dir / "metrics.json").read_text())["loss_curves"]
    b = json.loads((out / "metrics.json").read_text())["loss_curves"]
    assert "dynamic/total" in a and a == b


def test_overrides_seed_and_frames_resolve_into_the_config():
    cfg = resolve_config(
        "cpu-tiny",
        prompt="x",
        seed=7,
        frames=5,
        overrides=["static.optim.steps=3", "export.formats=glb,usd"],
    )
    assert cfg.seed == 7 and cfg.dynamic.seed == 7
    assert cfg.priors.mvdream.seed == cfg.priors.sds.seed == cfg.priors.video.seed == 7
    assert cfg.dynamic.num_frames == 5 and cfg.static.optim.steps == 3
    assert cfg.export.formats == ("glb", "usd")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "static.optim.stepz=3"], "unknown config key static.optim.stepz"),
        (["--set", "static.optim.steps=-3"], "out of range"),
        (["--set", "export.formats=glb,blend"], "unknown format 'blend'"),
        (["--preset", "huge"], "unknown preset"),
        (["--frames", "0"], "out of range"),
    ],
)
def test_bad_options_are_rejected_before_any_work(args, message, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["generate", PROMPT, "--preset", "cpu-tiny", "--out", str(out), *args]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_missing_weights_fail_with_the_models_error_before_the_run_directory(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.setenv("HF_HOME", str(tmp_path / "empty-cache"))
    out = tmp_path / "run"
    cfg = resolve_config("paper", prompt=PROMPT)
    with pytest.raises(ModelNotAvailableError, match="textmesh4d models download"):
        generate(cfg, out, progress=False)
    assert not out.exists()
    assert main(["generate", PROMPT, "--out", str(out)]) == 2
    assert "models download" in capsys.readouterr().err


def test_an_existing_run_directory_needs_force(finished, capsys):
    result, _ = finished
    assert main(["generate", PROMPT, "--preset", "cpu-tiny", "--out", str(result.run_dir)]) == 2
    assert "--force" in capsys.readouterr().err


def test_resume_takes_no_other_options(finished, capsys):
    result, _ = finished
    assert main(["generate", "--resume", str(result.run_dir), "--seed", "3"]) == 2
    assert "--resume continues a run with its own config" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="not a run directory"):
        resume(result.run_dir / "previews", progress=False)


def test_animate_a_textured_mesh_keeps_its_texture_and_units(tmp_path):
    # the cube asset, moved and scaled, so exports must undo the normalization
    folder = tmp_path / "mesh"
    folder.mkdir()
    for name in ("cube.mtl", "cube.png"):
        shutil.copy(ASSETS / name, folder / name)
    lines = []
    for line in (ASSETS / "cube.obj").read_text().splitlines():
        if line.startswith("v "):
            x, y, z = (float(t) for t in line.split()[1:4])
            line = f"v {3 * x + 1} {3 * y + 2} {3 * z - 1}"
        lines.append(line)
    (folder / "box.obj").write_text("\n".join(lines) + "\n")
    user = load_mesh(folder / "box.obj")
    out = tmp_path / "run"
    args = ["animate", str(folder / "box.obj"), "a box hopping", "--preset", "cpu-tiny"]
    args += [
        "--out",
        str(out),
        "--quiet",
        "--set",
        "dynamic.steps=2",
        "--set",
        "export.formats=glb",
    ]
    assert main(args) == 0
    result = load_file(out / RESULT_NAME)
    assert torch.equal(result["texture"], user.texture)
    assert "vertex_colors" not in result
    back = read_sequence(out / "animation.glb")
    assert torch.allclose(back.mesh.vertices, user.vertices, atol=1e-5)
    assert back.frames.shape == (4, user.num_vertices, 3)
    assert not (out / "canonical.glb").exists()  # no static stage
