"""The demo and fit jobs through the command line, with a reduced budget."""

from __future__ import annotations

import json

import pytest
import torch

from textmesh4d.cli import main
from textmesh4d.config import load_config
from textmesh4d.demo import DemoConfig, _normalized_cameras
from textmesh4d.dynamic.scenes import load_scene
from textmesh4d.dynamic.stage import DynamicStage
from textmesh4d.export import read_sequence
from textmesh4d.geometry.mesh import Normalization, load_mesh
from textmesh4d.guidance.reference import ReferenceGuidance
from textmesh4d.render import Cameras

FIT_SMALL = [
    "--resolution", "48", "--quiet", "--set", "export.preview_resolution=64",
    "--set", "metric_samples=2000", "--set", "stage.views_per_step=4",
]  # fmt: skip
SMALL = ["--frames", "4", "--set", "reference_resolution=48", *FIT_SMALL]


def test_demo_writes_a_fitted_run_directory(tmp_path, capsys):
    out = tmp_path / "demo"
    assert (
        main(["demo", "--out", str(out), "--scene", "tube", "--steps", "25", "--seed", "3", *SMALL])
        == 0
    )
    printed = capsys.readouterr().out
    assert f"textmesh4d view {out / 'animation.glb'}" in printed

    cfg = load_config(DemoConfig, out / "config.json")
    assert (cfg.scene, cfg.stage.steps, cfg.stage.num_frames, cfg.stage.seed) == ("tube", 25, 4, 3)
    metrics = json.loads((out / "metrics.json").read_text())
    # the fit moves the mesh toward the ground truth: below the unmoved mesh's error
    assert metrics["chamfer_mean"] < 0.5 * metrics["static_chamfer_mean"]
    assert metrics["skipped_steps"] == 0 and metrics["steps"] == 25
    for name in (
        "animation.glb",
        "animation.usd",
        "animation.mp4",
        "animation.gif",
        "run.log",
        "canonical.obj",
    ):
        assert (out / name).is_file(), name

    # the GLB holds the 4 fitted frames of the scene's mesh
    scene = load_scene("tube", 4)
    sequence = read_sequence(out / "animation.glb")
    assert sequence.frames.shape == (4, scene.mesh.num_vertices, 3)
    # the saved reference views are the demo's renders of the ground truth, re-readable by `fit`
    reference = ReferenceGuidance.from_folder(out / "reference")
    assert (reference.num_views, reference.num_frames, reference.resolution) == (8, 4, (48, 48))

    # an existing run directory is refused without --force
    assert main(["demo", "--out", str(out), "--steps", "1", *SMALL]) == 2
    assert "exists" in capsys.readouterr().err

    # fit on the demo's own files: canonical mesh + reference folder
    fit_out = tmp_path / "fit"
    assert (
        main(
            [
                "fit",
                str(out / "canonical.obj"),
                str(out / "reference"),
                "--out",
                str(fit_out),
                "--steps",
                "2",
                *FIT_SMALL,
            ]
        )
        == 0
    )
    fit_metrics = json.loads((fit_out / "metrics.json").read_text())
    assert fit_metrics["job"] == "fit" and fit_metrics["num_frames"] == 4
    fitted = read_sequence(fit_out / "animation.glb")
    mesh = load_mesh(out / "canonical.obj")
    # two steps move the mesh little; the export is back in the mesh's own units
    assert float((fitted.frames - mesh.vertices).abs().max()) < 0.1


def test_normalized_cameras_see_normalized_points_at_the_same_pixels():
    cams = Cameras.orbit(
        torch.tensor([10.0, 40.0]),
        torch.tensor([30.0, -100.0]),
        7.0,
        35.0,
        (24, 32),
        target=(1.0, 2.0, 3.0),
    )
    points = torch.randn(50, 3, generator=torch.Generator().manual_seed(0)) + torch.tensor(
        [1.0, 2.0, 3.0]
    )
    norm = Normalization(offset=torch.tensor([1.0, 2.5, 2.0]), scale=0.2)
    uv, depth = cams.project(points)
    uv_n, depth_n = _normalized_cameras(cams, norm).project(norm.apply(points))
    torch.testing.assert_close(uv_n, uv, atol=1e-3, rtol=0)
    torch.testing.assert_close(depth_n, depth * 0.2, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("compiled", [False, True])
def test_ctrl_c_in_a_demo_says_how_to_start_over_and_that_command_works(
    compiled, tmp_path, capsys, monkeypatch
):
    out = tmp_path / "demo"
    calls = []
    original = DynamicStage.step

    def ctrl_c_at_step_2(self, i):
        calls.append(i)
        if i == 2 and len(calls) == 3:  # the first run only
            if not compiled:
                raise KeyboardInterrupt
            # CPython's form when the interrupt lands inside a compiled kernel
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt as cause:
                raise SystemError(
                    "<numba kernel> returned a result with an exception set"
                ) from cause
        return original(self, i)

    monkeypatch.setattr(DynamicStage, "step", ctrl_c_at_step_2)
    args = ["demo", "--out", str(out), "--scene", "tube", "--steps", "4", *SMALL]
    assert main(args) == 130
    err = capsys.readouterr().err.strip().splitlines()
    said = f"run the same command with --out {out} --force to start it over"
    assert err == [f"error: demo interrupted; it keeps no checkpoints: {said}"]
    assert "interrupted" in (out / "run.log").read_text()
    assert main([*args, "--force"]) == 0  # what the line says to do
    assert json.loads((out / "metrics.json").read_text())["steps"] == 4
