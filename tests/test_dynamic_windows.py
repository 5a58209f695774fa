"""Windows and loops of the dynamic stage: the sampler, per-frame Adam, wrap smoothness, resume, errors."""

from __future__ import annotations

import io
import math

import pytest
import torch

from textmesh4d.config import apply_overrides
from textmesh4d.dynamic.deformations.base import per_frame_optimizer_state
from textmesh4d.dynamic.motions import apply_motion
from textmesh4d.dynamic.stage import DynamicStage, DynamicStageConfig
from textmesh4d.dynamic.windows import WindowSampler, make_window, resolve_window
from textmesh4d.errors import ConfigError
from textmesh4d.geometry import primitives
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.regularizers import ArapRegularizer, dof_loss, offset_smoothness_loss
from textmesh4d.geometry.sampling import sample_surface
from textmesh4d.guidance.base import GuidanceInput
from textmesh4d.guidance.reference import ReferenceGuidance
from textmesh4d.render import Cameras, render


def _plane(n: int = 4) -> Mesh:
    v, f, uv, uvf = primitives.grid_uv(n, n, 1.0, 1.0)
    i = torch.arange(32)
    checker = ((i[:, None] // 4 + i[None, :] // 4) % 2).float()[..., None]
    texture = (0.1 + checker * torch.tensor([0.8, 0.6, 0.1])).contiguous()
    return Mesh(v, f, uv, uvf, texture)


def _reference(mesh: Mesh, gt: torch.Tensor, res: int = 16) -> ReferenceGuidance:
    cams = Cameras.orbit(
        torch.full((4,), 20.0), torch.tensor([-60.0, -20.0, 20.0, 60.0]), 2.0, 40.0, (res, res)
    )
    return ReferenceGuidance.from_sequence(
        gt, mesh.faces, cams, uvs=mesh.uvs, uv_faces=mesh.uv_faces, texture=mesh.texture
    )


# ----------------------------------------------------------------------------- the sampler

CASES = [
    (length, size, loop, kind)
    for length, size in ((12, 12), (12, 4), (13, 5), (48, 12), (7, 2))
    for loop in (False, True)
    for kind in ("random", "stride")
]


@pytest.mark.parametrize(("length", "size", "loop", "kind"), CASES)
def test_every_frame_and_pair_is_drawn_within_the_bound_and_only_loops_wrap(
    length, size, loop, kind
):
    sampler = WindowSampler(length, size, loop, kind, seed=3)
    bound = sampler.coverage_bound()
    # the bound of the module docstring, derived from the number of starts or the stride
    starts = length if loop else length - size + 1
    stride = max(size - 1, 1)
    if kind == "random":
        assert bound == 2 * starts - 1
    elif loop:
        assert bound == math.ceil(length / stride)
    else:
        assert bound == 2 * (math.ceil((length - size) / stride) + 1) - 1
    windows = [sampler.next() for _ in range(4 * bound + 7)]
    pairs_all = {(i, (i + 1) % length) for i in range(length if loop else length - 1)}
    for w in windows:
        frames = w.frames.tolist()
        assert len(frames) == size and len(set(frames)) == size
        assert all(b == (a + 1) % length for a, b in zip(frames, frames[1:]))
        if not loop:  # no window wraps without a loop
            assert frames == list(range(frames[0], frames[0] + size))
    # from any step on, the next `bound` windows cover every frame and every pair
    for first in range(len(windows) - bound + 1):
        seen, pairs = set(), set()
        for w in windows[first : first + bound]:
            f = w.frames.tolist()
            seen |= set(f)
            pairs |= set(zip(f, f[1:]))
        assert seen == set(range(length))
        if size > 1:
            assert pairs == pairs_all, (first, pairs_all - pairs)
    if loop and size < length:
        assert any(
            (length - 1, 0) in set(zip(w.frames.tolist(), w.frames.tolist()[1:])) for w in windows
        )


def test_the_sampler_state_continues_the_same_sequence():
    a = WindowSampler(20, 6, True, "random", seed=1)
    for _ in range(9):
        a.next()
    buffer = io.BytesIO()
    torch.save(a.state_dict(), buffer)
    buffer.seek(0)
    b = WindowSampler(20, 6, True, "random", seed=99)
    b.load_state_dict(torch.load(buffer, weights_only=True))
    assert [a.next_start() for _ in range(30)] == [b.next_start() for _ in range(30)]


def test_chains_take_the_neighbours_and_wrap_only_in_loops():
    w = make_window(3, 4, 10, loop=False)
    assert w.chain.tolist() == [2, 3, 4, 5, 6, 7] and w.in_window.tolist() == [0, 1, 1, 1, 1, 0]
    assert w.pairs_total == 9
    assert make_window(0, 4, 10, loop=False).chain.tolist() == [0, 1, 2, 3, 4]
    assert make_window(6, 4, 10, loop=False).chain.tolist() == [5, 6, 7, 8, 9]
    w = make_window(8, 4, 10, loop=True)
    assert w.frames.tolist() == [8, 9, 0, 1] and w.chain.tolist() == [7, 8, 9, 0, 1, 2]
    assert w.pairs_total == 10
    # a loop window of all frames: every pair once, the wrap pair included
    w = make_window(2, 5, 5, loop=True)
    assert w.chain.tolist() == [2, 3, 4, 0, 1, 2] and bool(w.in_window.all())
    assert make_window(0, 5, 5, loop=False).is_everything


def test_window_defaults_and_bad_inputs_are_one_line_errors():
    assert resolve_window(None, 48, 24) == 24
    assert resolve_window(None, 12, 24) == 12
    assert resolve_window(None, 30, None) == 30
    assert resolve_window(0, 30, 24) == 30
    for overrides in (
        ["num_frames=8", "window=12"],  # W > L without a loop
        ["num_frames=8", "window=12", "loop=true"],  # L < W with a loop
        ["num_frames=1", "loop=true"],  # a loop of one frame
    ):
        with pytest.raises(ConfigError) as err:
            apply_overrides(DynamicStageConfig(), overrides)
        assert "\n" not in str(err.value)
    assert "wrap into itself" in str(
        pytest.raises(
            ConfigError,
            apply_overrides,
            DynamicStageConfig(),
            ["num_frames=8", "window=12", "loop=true"],
        ).value
    )


# ----------------------------------------------------------------------------- the stage


def _unwindowed_vertex_run(mesh, guidance, cfg) -> torch.Tensor:
    """The stage before windows, written out: one (L,V,3) offset tensor and one Adam."""
    gen = torch.Generator().manual_seed(cfg.seed)
    offsets = torch.zeros(cfg.num_frames, *mesh.vertices.shape, requires_grad=True)
    opt = torch.optim.Adam([{"params": [offsets], "lr": cfg.lr_vertex_offsets}])
    arap = ArapRegularizer(mesh.vertices, mesh.faces)
    samples = sample_surface(mesh.vertices, mesh.faces, cfg.dof_samples, gen)
    length = cfg.num_frames
    for step in range(cfg.steps):
        opt.zero_grad(set_to_none=True)
        frames = mesh.vertices + offsets
        prop = guidance.propose_cameras(step, cfg.views_per_step, gen)
        cams = prop.cameras.with_resolution((cfg.resolution, cfg.resolution))
        b = len(cams)
        out = render(
            frames.unsqueeze(0).expand(b, length, -1, 3).reshape(b * length, -1, 3),
            mesh.faces, cams.repeat_interleave(length), uvs=mesh.uvs, uv_faces=mesh.uv_faces,
            texture=mesh.texture, background=cfg.background, shading=cfg.shading,
            antialias=cfg.antialias,
        )  # fmt: skip
        h, w = out.rgb.shape[1:3]
        loss = guidance(
            GuidanceInput(
                out.rgb.reshape(b, length, h, w, 3),
                cams,
                step,
                cfg.steps,
                alpha=out.alpha.reshape(b, length, h, w, 1),
                view_ids=prop.view_ids,
            )  # fmt: skip
        ).loss
        loss = loss + cfg.lambda_smooth * offset_smoothness_loss(offsets)
        loss = loss + cfg.lambda_lsr * arap(frames)
        loss = loss + cfg.lambda_dof * dof_loss(frames, mesh.vertices, mesh.faces, *samples)
        loss.backward()
        opt.step()
    return (mesh.vertices + offsets).detach()


def test_a_full_window_run_equals_the_unwindowed_stage():
    mesh = _plane()
    gt = apply_motion(mesh.vertices, "bend", 4, 0.5)
    guidance = _reference(mesh, gt)
    cfg = DynamicStageConfig(num_frames=4, steps=3, resolution=16, deformation="vertex")
    for window in (None, 0, 4):
        for starts in ("random", "stride"):
            run_cfg = apply_overrides(cfg, [f"window={window}", f"window_starts={starts}"])
            frames = DynamicStage(mesh, guidance, run_cfg).run(progress=False).frames
            assert torch.equal(frames, _unwindowed_vertex_run(mesh, guidance, cfg))


@pytest.mark.parametrize("deformation", ["jacobian", "vertex", "rig"])
def test_frames_outside_the_window_do_not_move_and_keep_their_moments(deformation):
    mesh = _plane()
    gt = apply_motion(mesh.vertices, "wave", 6, 0.1)
    cfg = DynamicStageConfig(
        num_frames=6, window=2, window_starts="stride", steps=4, resolution=16,
        deformation=deformation, rig_handles=4,
    )  # fmt: skip
    stage = DynamicStage(mesh, _reference(mesh, gt), cfg)
    # stride windows: frames 0-1, then 1-2, then 2-3
    before = stage.frames().detach().clone()
    stage.step(0)
    after0 = stage.frames().detach().clone()
    assert not torch.equal(after0[:2], before[:2]) and torch.equal(after0[2:], before[2:])
    state0 = {k: {n: t.clone() for n, t in v.items()} for k, v in stage.optimizer.state.items()}
    stage.step(1)
    stage.step(2)
    after2 = stage.frames().detach()
    # frame 0 took no part in steps 1 and 2: neither it nor its Adam state moved
    assert torch.equal(after2[0], after0[0]) and torch.equal(after2[4:], before[4:])
    frame0 = [p for g in stage.optimizer.param_groups for p in g["params"][:1]]
    for p in frame0:
        saved = state0[p]
        assert all(torch.equal(stage.optimizer.state[p][n], saved[n]) for n in saved)
        assert int(stage.optimizer.state[p]["step"]) == 1


def test_loop_smoothness_couples_the_last_frame_with_the_first():
    mesh = _plane(3)
    gt = apply_motion(mesh.vertices, "wave", 5, 0.1)
    for loop, pairs in ((False, 4), (True, 5)):
        cfg = DynamicStageConfig(num_frames=5, window=5, loop=loop, deformation="vertex")
        stage = DynamicStage(mesh, _reference(mesh, gt), cfg)
        with torch.no_grad():
            stage.vertex_offsets[4] = 0.5  # frame 4 alone is offset
        window = stage.sampler.next()
        smooth = stage.deformation.smoothness(window, stage.frames(window.frames))
        # |O_3 − O_4|₁ = 0.5·3V (and |O_4 − O_0|₁ again with a loop) over V·pairs
        expected = 0.5 * 3 * (2 if loop else 1) / pairs
        assert float(smooth.detach()) == pytest.approx(expected, rel=1e-6)


def _windowed_cfg(deformation: str) -> DynamicStageConfig:
    return DynamicStageConfig(
        num_frames=6, window=3, loop=True, steps=6, resolution=16, deformation=deformation,
        rig_handles=4,
    )  # fmt: skip


@pytest.mark.parametrize("deformation", ["jacobian", "vertex"])
def test_a_windowed_stage_resumed_from_its_state_continues_exactly(deformation):
    mesh = _plane()
    gt = apply_motion(mesh.vertices, "bend", 6, 0.3)
    cfg = _windowed_cfg(deformation)

    def build() -> DynamicStage:
        return DynamicStage(mesh, _reference(mesh, gt), cfg)

    whole = build()
    for i in range(6):
        whole.step(i)
    first = build()
    for i in range(3):
        first.step(i)
    buffer = io.BytesIO()
    torch.save(first.state_dict(), buffer)  # the pipeline's checkpoint format
    buffer.seek(0)
    second = build()
    second.load_state_dict(torch.load(buffer, weights_only=True))
    for i in range(3, 6):
        second.step(i)
    assert torch.equal(whole.frames().detach(), second.frames().detach())
    assert not torch.equal(whole.frames().detach(), build().frames().detach())


def test_a_state_saved_before_per_frame_parameters_is_split_per_frame():
    mesh = _plane()
    gt = apply_motion(mesh.vertices, "bend", 4, 0.3)
    cfg = DynamicStageConfig(num_frames=4, steps=2, resolution=16, deformation="vertex")
    stage = DynamicStage(mesh, _reference(mesh, gt), cfg)
    stage.step(0)
    stage.step(1)
    new = stage.optimizer.state_dict()
    # the layout of one (L,V,3) tensor in one group
    group = {k: v for k, v in new["param_groups"][0].items() if k != "params"}
    per_frame = [new["state"][i] for i in range(4)]
    legacy = {
        "state": {
            0: {
                "step": per_frame[0]["step"].clone(),
                "exp_avg": torch.stack([s["exp_avg"] for s in per_frame]),
                "exp_avg_sq": torch.stack([s["exp_avg_sq"] for s in per_frame]),
            }
        },
        "param_groups": [group | {"params": [0]}],
    }
    back = per_frame_optimizer_state(legacy, stage.optimizer)
    assert back["param_groups"][0]["params"] == [0, 1, 2, 3]
    for i in range(4):
        for name in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(back["state"][i][name], new["state"][i][name])


# ----------------------------------------------------------------------------- commands


@pytest.mark.parametrize(
    "argv",
    [
        ["demo", "--seconds", "0"],
        ["demo", "--loop", "--frames", "1"],
        ["demo", "--window", "20"],  # the demo's 12 frames
        ["demo", "--loop", "--frames", "6", "--window", "8"],
        ["demo", "--frames", "6", "--seconds", "1"],
        ["generate", "a flag", "--preset", "cpu-tiny", "--window", "9"],  # cpu-tiny: 4 frames
        ["animate", "mesh.obj", "a wave", "--preset", "cpu-tiny", "--loop", "--seconds", "0.05"],
    ],
)
def test_bad_clip_options_are_one_line_errors_before_any_work(argv, tmp_path, capsys):
    from textmesh4d.cli import main

    out = tmp_path / "run"
    code = main([*argv, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code != 0 and err.startswith("error: ") and "\n" not in err, err
    assert not out.exists()


def test_seconds_and_fps_set_the_frames_the_window_and_the_playback_rate():
    from textmesh4d.dynamic.options import clip_overrides

    items = clip_overrides("stage", "export", window=12, loop=True, seconds=2.0, fps=12)
    assert items == ["stage.window=12", "stage.loop=true", "stage.num_frames=24", "export.fps=12"]
    assert clip_overrides("dynamic", "export", seconds=0.5) == [
        "dynamic.num_frames=12",
        "export.fps=24.0",
    ]
    with pytest.raises(ConfigError, match="--resume"):
        clip_overrides("dynamic", "export", loop=True, resume=True)


def test_batch_lines_take_window_loop_and_seconds(tmp_path):
    from textmesh4d.batch.jobs import read_prompts

    path = tmp_path / "p.jsonl"
    path.write_text(
        '{"prompt": "a bird", "seconds": 2, "window": 12, "loop": true, "set": ["dynamic.steps=5"]}\n'
        '{"prompt": "a cat"}\n'
    )
    first, second = read_prompts(path)
    assert first.overrides == (
        "dynamic.window=12",
        "dynamic.loop=true",
        "dynamic.num_frames=48",
        "export.fps=24.0",
        "dynamic.steps=5",
    )
    assert second.overrides == ()
    path.write_text('{"prompt": "a bird", "seconds": 0}\n')
    with pytest.raises(ConfigError, match="p.jsonl:1: --seconds must be positive"):
        read_prompts(path)


def test_an_interrupted_windowed_loop_run_resumes_to_the_uninterrupted_result(
    tmp_path, monkeypatch
):
    import json
    from pathlib import Path

    from textmesh4d.pipeline import generate, resolve_config, resume
    from textmesh4d.pipeline.state import CHECKPOINT_NAME

    mesh = Path(__file__).resolve().parents[1] / "src" / "textmesh4d" / "assets" / "cube.obj"
    overrides = [
        "dynamic.steps=6", "dynamic.num_frames=6", "dynamic.window=3", "dynamic.loop=true",
        "checkpoints.every=2", "checkpoints.preview_every=0", "export.formats=(glb,)",
        "evaluation.clip_score=false", "threads=1",
    ]  # fmt: skip
    cfg = resolve_config("cpu-tiny", prompt="a box hopping", from_mesh=mesh, overrides=overrides)
    whole = generate(cfg, tmp_path / "whole", progress=False)

    real_step = DynamicStage.step

    class Cut(Exception):
        """The process dies here (a stand-in for a kill)."""

    def stop_at_four(self, step):
        if step == 4:  # after the checkpoint of step 4
            raise Cut
        return real_step(self, step)

    monkeypatch.setattr(DynamicStage, "step", stop_at_four)
    with pytest.raises(Cut):
        generate(cfg, tmp_path / "cut", progress=False)
    monkeypatch.setattr(DynamicStage, "step", real_step)
    saved = torch.load(tmp_path / "cut" / CHECKPOINT_NAME, weights_only=True)["dynamic"]
    assert saved["step"] == 4 and saved["stage"]["window"]["count"] == 4  # resumes mid-way
    resumed = resume(tmp_path / "cut", progress=False)
    assert torch.equal(resumed.frames, whole.frames)
    metrics = json.loads((tmp_path / "whole" / "metrics.json").read_text())
    closure = metrics["loop_closure"]
    assert closure["wrap_displacement"] > 0 and closure["displacement_ratio"] is not None


def test_a_reference_scored_a_window_at_a_time_compares_those_frames():
    mesh = _plane(3)
    gt = apply_motion(mesh.vertices, "twist", 6, 0.4)
    guidance = _reference(mesh, gt)
    frames = torch.rand(2, 3, 16, 16, 3, generator=torch.Generator().manual_seed(0))
    cams, ids = guidance.cameras[[1, 3]], torch.tensor([1, 3])
    wrapped = torch.tensor([5, 0, 1])  # a loop window over the wrap
    loss = guidance(GuidanceInput(frames, cams, 0, 1, view_ids=ids, frame_ids=wrapped)).loss
    target = guidance.targets[ids][:, wrapped]
    assert torch.equal(loss, ((frames - target) ** 2).sum() / 2)


def test_demo_and_fit_take_the_clip_options(tmp_path, capsys):
    import json

    from textmesh4d.cli import main
    from textmesh4d.export import read_sequence

    small = ["--quiet", "--resolution", "24", "--set", "export.formats=(glb,)"]
    small += ["--set", "metric_samples=500", "--set", "reference_resolution=24"]
    out = tmp_path / "demo"
    argv = ["demo", "--out", str(out), "--scene", "tube", "--steps", "3"]
    argv += ["--seconds", "0.5", "--fps", "12", "--window", "3", "--loop", *small]
    assert main(argv) == 0, capsys.readouterr().err
    metrics = json.loads((out / "metrics.json").read_text())
    assert (metrics["num_frames"], metrics["window"], metrics["loop"]) == (6, 3, True)
    assert metrics["stage"]["window_starts"] == "random"
    assert set(metrics["loop_closure"]) >= {"wrap_displacement", "displacement_ratio"}
    # the ground truth loops: its wrap step is an ordinary step
    assert 0.5 < metrics["gt_loop_closure"]["displacement_ratio"] < 2.0
    assert read_sequence(out / "animation.glb").frames.shape[0] == 6

    fit = ["fit", str(out / "canonical.obj"), str(out / "reference"), "--steps", "2"]
    fit += ["--quiet", "--resolution", "24", "--set", "export.formats=(glb,)"]
    fit += ["--set", "metric_samples=500"]
    assert main([*fit, "--out", str(tmp_path / "fit"), "--loop", "--window", "4"]) == 0
    fitted = json.loads((tmp_path / "fit" / "metrics.json").read_text())
    assert (fitted["num_frames"], fitted["window"], fitted["loop"]) == (6, 4, True)
    # the folder fixes L: a window above it, or --seconds that disagree, stop before any work
    for extra in (["--window", "7"], ["--seconds", "1", "--fps", "12"]):
        capsys.readouterr()
        bad = tmp_path / "bad"
        assert main([*fit, "--out", str(bad), *extra]) != 0
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and not bad.exists(), err


def test_video_priors_name_their_native_frame_count():
    from types import SimpleNamespace

    from textmesh4d.guidance.base import Guidance
    from textmesh4d.guidance.video import MODELSCOPE_MODEL, VideoSDS, VideoSDSConfig

    native = VideoSDS.native_frames.fget
    assert native(SimpleNamespace(config=VideoSDSConfig())) == 24  # ZeroScope v2 576w
    assert native(SimpleNamespace(config=VideoSDSConfig(model=MODELSCOPE_MODEL))) == 16
    assert native(SimpleNamespace(config=VideoSDSConfig(native_frames=8))) == 8
    assert Guidance.native_frames is None and ReferenceGuidance.native_frames is None
