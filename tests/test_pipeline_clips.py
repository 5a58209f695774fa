"""Several named clips of one character in one run: the demo's flag fitted twice with
reference guidance into one GLB, ``animate --clip`` on the CPU with tiny priors, a run
stopped between clips and inside a clip resuming to the same files, and bad clip options."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from test_export_formats import khronos_validate
from textmesh4d.cli import main
from textmesh4d.dynamic.motions import apply_motion
from textmesh4d.dynamic.scenes import load_scene
from textmesh4d.dynamic.stage import DynamicStage, DynamicStageConfig
from textmesh4d.errors import ConfigError
from textmesh4d.export import MeshSequence, read_usd, write_all
from textmesh4d.export.blender import find_blender, run_jobs
from textmesh4d.export.clips import MeshClips
from textmesh4d.export.gltf import read_glb_clips
from textmesh4d.export.rig import RigConfig
from textmesh4d.guidance.reference import ReferenceGuidance
from textmesh4d.pipeline import CHECKPOINT_NAME, RESULT_NAME, generate, resolve_config, resume
from textmesh4d.pipeline import run as run_module
from textmesh4d.pipeline.clips import ClipConfig, clip_dynamic_config, clips_from_options
from textmesh4d.pipeline.state import read_checkpoint

ASSETS = Path(__file__).resolve().parents[1] / "src" / "textmesh4d" / "assets"
OVERRIDES = ["dynamic.steps=3", "threads=1", "export.formats=[glb,usd,glb-skinned]"]
OVERRIDES += ["export.rig.bones=3", "export.rig.iterations=5", "export.rig.threads=1"]
OVERRIDES += ["checkpoints.preview_every=2"]
CLIPS = ["--clip", "hop=a box hopping", "--clip", "spin=a box spinning"]
CLIPS += ["--clip-frames", "spin=3", "--clip-loop", "spin"]


def test_two_clips_of_the_demo_flag_make_one_glb_one_rig_and_one_fbx(tmp_path):
    scene = load_scene("flag", 4)
    mesh = scene.mesh
    cameras = scene.cameras(48)
    motions = {"wave": scene.gt_frames, "bend": apply_motion(mesh.vertices, "bend", 4, 0.6)}
    stage = DynamicStageConfig(num_frames=4, resolution=48, steps=20, views_per_step=2)
    clips = {}
    for name, truth in motions.items():
        guidance = ReferenceGuidance.from_sequence(
            truth.float(), mesh.faces, cameras, uvs=mesh.uvs, uv_faces=mesh.uv_faces,
            texture=mesh.texture,
        )  # fmt: skip
        frames = DynamicStage(mesh, guidance, stage).run(progress=False).frames.detach()
        clips[name] = MeshSequence(mesh, frames.float(), fps=12.0, loop=name == "bend")
    clips = MeshClips(clips)
    formats = ["glb", "glb-skinned", "fbx"]
    paths = write_all(clips, tmp_path, formats=formats, rig=RigConfig(bones=4, iterations=8))
    reports = khronos_validate([paths["glb"], paths["glb-skinned"]])
    for report in reports:
        assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]
    back = read_glb_clips(paths["glb"])
    assert back.names == ["wave", "bend"] and back["bend"].loop
    for name in clips:
        assert torch.allclose(back[name].frames, clips[name].frames, atol=1e-5)
    # the two fits move the flag differently, and the rig reports each clip's error
    assert (clips["wave"].frames - clips["bend"].frames).abs().max() > 0.05
    summary = json.loads((tmp_path / "animation_rig.json").read_text())
    assert list(summary["clips"]) == ["wave", "bend"]
    assert max(c["max"] for c in summary["clips"].values()) == pytest.approx(
        summary["error"]["max"]
    )
    # one FBX (the rig's armature) with a take per clip, as Blender reads it back
    job = {"op": "sample", "src": str(paths["fbx"]), "fps": 12.0, "out": str(tmp_path / "f.npz")}
    (report,) = run_jobs([job], find_blender())
    takes = {c["name"]: c["frames"] for c in report["clips"]}
    assert takes == {"wave": 4, "bend": 5}  # the loop ends on frame 0 again


def test_clip_settings_override_the_dynamic_config():
    dynamic = DynamicStageConfig(num_frames=12)
    clip = ClipConfig(name="walk", prompt="walking", seconds=0.5, loop=True)
    out = clip_dynamic_config(dynamic, clip, fps=24.0)
    assert out.num_frames == 12 and out.loop and dynamic.loop is False
    assert clip_dynamic_config(dynamic, dataclasses.replace(clip, seconds=1.3), 10).num_frames == 13
    assert clip_dynamic_config(dynamic, ClipConfig("a", "x", num_frames=5), 24).num_frames == 5
    same = clip_dynamic_config(dynamic, ClipConfig("a", "x"), 24)
    assert same == dynamic  # nothing set: the run's dynamic stage as it is
    clips = clips_from_options(["a=x", "b=y"], ["b=7"], None, ["a"])
    assert [(c.name, c.num_frames, c.loop) for c in clips] == [("a", None, True), ("b", 7, None)]
    for args, message in [
        ((["a=x", "a=y"],), "used twice"),
        ((["a=  "],), "empty prompt"),
        ((["walk"],), "NAME=VALUE"),
        ((["a=x"], ["b=3"]), "no --clip of that name"),
        ((["1a=x"],), "not starting with a digit"),
    ]:
        with pytest.raises(ConfigError, match=message):
            clips_from_options(*args)


def _animate(out: Path, *extra: str) -> list[str]:
    args = ["animate", str(ASSETS / "cube.obj"), *CLIPS, "--preset", "cpu-tiny"]
    args += ["--out", str(out), "--quiet"]
    for item in OVERRIDES:
        args += ["--set", item]
    return [*args, *extra]


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("clips") / "whole"
    assert main(_animate(out)) == 0
    return out


def test_animate_with_clips_writes_one_glb_and_a_usd_per_clip(whole):
    clips = read_glb_clips(whole / "animation.glb")
    assert clips.names == ["hop", "spin"]
    assert clips["hop"].num_frames == 4 and not clips["hop"].loop  # cpu-tiny's 4 frames
    assert clips["spin"].num_frames == 3 and clips["spin"].loop
    result = load_file(whole / RESULT_NAME)
    assert torch.equal(result["frames"], result["frames_hop"])
    for name in ("hop", "spin"):
        usd = read_usd(whole / f"animation_{name}.usd")
        assert np.allclose(usd.frames.numpy(), clips[name].frames.numpy(), atol=1e-5)
        # the GLB holds the result's frames (in the mesh's units, undone by the exporters)
        assert usd.num_frames == result[f"frames_{name}"].shape[0]
    (report,) = khronos_validate([whole / "animation.glb"])
    assert report["errors"] == 0, report["messages"]
    metrics = json.loads((whole / "metrics.json").read_text())
    assert {k: v["prompt"] for k, v in metrics["clips"].items()} == {
        "hop": "a box hopping",
        "spin": "a box spinning",
    }
    assert "dynamic/spin/total" in metrics["loss_curves"]
    # the run's frames are its first clip's, and so are its figures
    assert metrics["geometry"] == metrics["clips"]["hop"]["geometry"]
    assert metrics["loop_closure"] == metrics["clips"]["hop"]["loop_closure"]
    rig = json.loads((whole / "animation_rig.json").read_text())
    assert [c["frames"] for c in rig["clips"].values()] == [4, 3]
    assert (whole / "checkpoints" / "clip_hop.pt").is_file()
    previews = sorted(p.name for p in (whole / "previews").glob("dynamic_*.png"))
    assert previews and all(n.startswith(("dynamic_hop_", "dynamic_spin_")) for n in previews)


class _Killed(Exception):
    pass


def _same_files(a: Path, b: Path) -> None:
    left, right = load_file(a / RESULT_NAME), load_file(b / RESULT_NAME)
    assert left.keys() == right.keys()
    for key in left:
        assert torch.equal(left[key], right[key]), key
    for name in ("animation.glb", "animation_skinned.glb"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_a_run_killed_after_its_first_clip_resumes_at_the_second(whole, tmp_path, monkeypatch):
    real = run_module._Run.checkpoint

    def checkpoint(self):
        real(self)
        runner = self.clip_runner
        if runner is not None and runner.index == 1 and self.dynamic is None:
            raise _Killed  # the process dies right after the first clip's checkpoint

    monkeypatch.setattr(run_module._Run, "checkpoint", checkpoint)
    out = tmp_path / "killed"
    torch.manual_seed(0)
    with pytest.raises(_Killed):
        main(_animate(out))
    monkeypatch.undo()
    state = read_checkpoint(out / CHECKPOINT_NAME)
    assert state["stage"] == "dynamic" and state["clips"] == {"index": 1, "done": ["hop"]}
    assert not (out / "animation.glb").exists()
    resume(out, progress=False)
    _same_files(out, whole)


def test_a_run_stopped_inside_its_second_clip_resumes_there(whole, tmp_path, monkeypatch, capsys):
    real = run_module._Run.dynamic_clip

    def dynamic_clip(self, dynamic, clip=None):
        if self.clip_runner.index == 1:
            self.live.stop_path.touch()  # the stop request: honoured after the next step
        return real(self, dynamic, clip)

    monkeypatch.setattr(run_module._Run, "dynamic_clip", dynamic_clip)
    out = tmp_path / "stopped"
    torch.manual_seed(0)
    assert main(_animate(out)) == 130  # RunStopped, as after Ctrl-C
    assert "stopped at dynamic clip spin step 1/3" in capsys.readouterr().err
    monkeypatch.undo()
    state = read_checkpoint(out / CHECKPOINT_NAME)
    assert state["clips"]["index"] == 1 and state["dynamic"]["step"] == 1
    resume(out, progress=False)
    _same_files(out, whole)


def test_bad_clip_options_are_one_line_before_any_work(tmp_path, capsys):
    for extra, message in [
        (["--clip", "hop=again"], "'hop' is used twice"),
        (["--clip", "jump="], "empty prompt"),
        (["--clip-frames", "walk=3"], "no --clip of that name"),
    ]:
        out = tmp_path / "bad"
        assert main(_animate(out, *extra)) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
        assert not out.exists()
    cfg = resolve_config("cpu-tiny", prompt="a box", from_mesh=str(ASSETS / "cube.obj"))
    cfg.clips = [ClipConfig("a", "x"), ClipConfig("A", "y")]
    with pytest.raises(ConfigError, match="used twice"):
        generate(cfg, tmp_path / "never", progress=False)
    assert not (tmp_path / "never").exists()


def test_batch_lines_take_clips(tmp_path):
    from textmesh4d.batch.jobs import Job, make_jobs, read_prompts

    path = tmp_path / "p.jsonl"
    path.write_text(
        '{"prompt": "a corgi", "clips": {"walk": "a corgi walking", "jump": "a corgi jumping"}}\n'
        '{"prompt": "a corgi"}\n'
    )
    with_clips, plain = make_jobs(read_prompts(path), preset="cpu-tiny")
    assert with_clips.clips == (("walk", "a corgi walking"), ("jump", "a corgi jumping"))
    cfg = with_clips.config()
    assert [(c.name, c.prompt) for c in cfg.clips] == list(with_clips.clips)
    assert plain.config().clips == [] and with_clips.name != plain.name
    # a line without clips keeps the job name it had (the key gains no entry)
    assert plain.name == Job(prompt="a corgi", seed=0, preset="cpu-tiny", line=2).name
    for line, message in [
        ('{"prompt": "x", "clips": {"a": "walk", "A": "run"}}', "used twice"),
        ('{"prompt": "x", "clips": {"a": ""}}', "empty prompt"),
        ('{"prompt": "x", "clips": ["a"]}', "expected a mapping"),
    ]:
        path.write_text(line + "\n")
        with pytest.raises(ConfigError, match=message) as err:
            read_prompts(path)
        assert str(err.value).startswith(f"{path}:1: ")


def test_the_app_takes_a_clips_field(tmp_path):
    import sys

    from test_app import FAKE_WORKER
    from textmesh4d.app.config import AppConfig
    from textmesh4d.app.jobs import JobQueue
    from textmesh4d.app.submit import Submitter

    queue = JobQueue(1, command=[sys.executable, "-c", FAKE_WORKER], poll_seconds=0.02)
    runs = tmp_path / "runs"
    submit = Submitter(AppConfig(runs=str(runs)), queue)
    try:
        with pytest.raises(ConfigError, match="'walk' is used twice"):
            submit.generate("a corgi", "cpu-tiny", 0, 0, "", "walk=a\nwalk=b")
        with pytest.raises(ConfigError, match="empty prompt"):
            submit.generate("a corgi", "cpu-tiny", 0, 0, "", "walk=")
        assert not runs.exists() or list(runs.iterdir()) == []  # nothing was queued
        clips = "# two motions\nwalk=a corgi walking\n\njump=a corgi jumping\n"
        job = submit.generate("a corgi", "cpu-tiny", 0, 0, "", clips)
        assert job.argv[job.argv.index("--clip") :][:4] == [
            "--clip",
            "walk=a corgi walking",
            "--clip",
            "jump=a corgi jumping",
        ]
        # the queued command line is one the CLI takes: its clips parse back the same
        from textmesh4d.pipeline.clips import clips_from_options

        given = [job.argv[i + 1] for i, a in enumerate(job.argv) if a == "--clip"]
        assert [c.name for c in clips_from_options(given)] == ["walk", "jump"]
    finally:
        queue.close()


def test_generate_with_clips_runs_the_static_stage_once(tmp_path):
    out = tmp_path / "gen"
    args = ["generate", "a box", "--clip", "a=a box hopping", "--clip", "b=a box spinning"]
    args += ["--preset", "cpu-tiny", "--out", str(out), "--quiet"]
    for item in ("dynamic.steps=2", "threads=1", "export.formats=glb"):
        args += ["--set", item]
    assert main(args) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["prompt"] == "a box" and [c["name"] for c in config["clips"]] == ["a", "b"]
    assert (out / "canonical.glb").is_file()  # the static stage's mesh, made once
    clips = read_glb_clips(out / "animation.glb")
    assert clips.names == ["a", "b"]
    result = load_file(out / RESULT_NAME)
    # both clips deform the one canonical mesh
    assert torch.equal(clips["a"].mesh.faces, clips["b"].mesh.faces)
    assert result["frames_a"].shape == result["frames_b"].shape
    assert not torch.equal(result["frames_a"], result["frames_b"])


def test_the_video_prior_of_several_clips_is_loaded_once():
    from textmesh4d.guidance.registry import build_guidances
    from textmesh4d.pipeline import cpu_tiny_config

    video = cpu_tiny_config().priors.video
    walk, jump = build_guidances(video, ["a corgi walking", "a corgi jumping"])
    assert walk.components.unet is jump.components.unet  # one set of weights
    assert walk.components.vae is jump.components.vae
    assert walk.components.text_encoder is None and jump.components.text_encoder is None
    assert not torch.equal(walk.prompts.text, jump.prompts.text)  # each its own prompt
    (alone,) = build_guidances(video, ["a corgi jumping"])
    assert torch.equal(alone.prompts.text, jump.prompts.text)  # as if built on its own
    with pytest.raises(ConfigError):
        build_guidances(video, ["a corgi walking", "  "])
