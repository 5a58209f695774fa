"""The static stage: refinement moves the surface where the images say, and a saved stage resumes exactly."""

from __future__ import annotations

import pytest
import torch

from textmesh4d.config import ConfigError, apply_overrides
from textmesh4d.geometry.primitives import icosphere
from textmesh4d.guidance.reference import ReferenceGuidance, ReferenceGuidanceConfig
from textmesh4d.render.camera import Cameras
from textmesh4d.static.neus import NeuS, NeuSConfig
from textmesh4d.static.refine import JacobianRefiner, render_color_field
from textmesh4d.static.stage import StaticStage, StaticStageConfig


def _sphere_targets(radius: float, res: int = 32) -> ReferenceGuidance:
    vertices, faces = icosphere(3, radius)
    cams = Cameras.orbit(
        torch.tensor([20.0, -20.0, 60.0, 0.0]),
        torch.tensor([0.0, 90.0, 180.0, 270.0]),
        2.0,
        40.0,
        (res, res),
    )
    cfg = ReferenceGuidanceConfig(reduction="mean", rgb_weight=0.0, mask_weight=1.0)
    return ReferenceGuidance.from_sequence(vertices[None], faces, cams, config=cfg)


def test_color_field_render_shows_the_field_at_the_visible_surface():
    vertices, faces = icosphere(3, 0.5)
    neus = NeuS(NeuSConfig())
    cams = Cameras.orbit(10.0, 30.0, 2.0, 40.0, (24, 24))
    out = render_color_field(vertices, faces, cams, neus, torch.zeros(3))
    inside = out.alpha[..., 0] > 0.999
    with torch.no_grad():
        expected = neus.color(out.points[inside])
    assert torch.allclose(out.rgb[inside], expected, atol=1e-6)
    assert ((out.points[inside].norm(dim=-1) - 0.5).abs() < 0.01).all()  # on the (faceted) sphere
    assert (out.rgb[out.alpha[..., 0] == 0] == 0).all()


def test_jacobian_refinement_grows_a_sphere_to_the_target_silhouettes():
    # silhouettes of a sphere of radius 0.45; the mesh starts at 0.4 and may only move
    # through J^s = I + ΔJ_s and the Poisson solve
    vertices, faces = icosphere(3, 0.4)
    refiner = JacobianRefiner(vertices, faces)
    guidance = _sphere_targets(0.45)
    neus = NeuS(NeuSConfig())
    opt = torch.optim.Adam([refiner.offsets], lr=0.01)
    for step in range(40):
        proposal = guidance.propose_cameras(step, 4)
        out = render_color_field(refiner.vertices(), faces, proposal.cameras, neus, torch.ones(3))
        from textmesh4d.guidance.base import GuidanceInput

        loss = guidance(
            GuidanceInput(
                out.rgb[:, None], proposal.cameras, step, 40, out.alpha[:, None], proposal.view_ids
            )
        ).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    radius = refiner.vertices().detach().norm(dim=-1)
    assert abs(float(radius.mean()) - 0.45) < 0.01
    assert float(radius.std()) < 0.01


def _tiny_config() -> StaticStageConfig:
    cfg = StaticStageConfig()
    h = cfg.neus.encoding.hashgrid
    h.levels, h.log2_hashmap_size, h.base_resolution = 3, 8, 8
    cfg.neus.sdf.hidden = cfg.neus.color.hidden = 16
    (
        cfg.neus.render.num_samples,
        cfg.neus.render.occupancy_resolution,
        cfg.neus.render.occupancy_update_every,
    ) = 12, 16, 3
    cfg.optim.steps, cfg.optim.lambda_3d, cfg.optim.lambda_2d = 6, 0.0, 1.0
    cfg.views.views, cfg.views.background = 2, "random"
    cfg.marching_cubes.resolution, cfg.marching_cubes.target_faces = 24, 300
    cfg.refine.steps, cfg.refine.lambda_3d, cfg.refine.lambda_2d, cfg.refine.dof_samples = (
        4,
        0.0,
        1.0,
        64,
    )
    cfg.texture.resolution, cfg.texture.padding = 32, 2
    return cfg


@pytest.mark.parametrize("stop", [("neus", 3), ("refine", 2)])
def test_a_stage_restored_from_its_state_finishes_identically(stop):
    cfg = _tiny_config()
    guidance = _sphere_targets(0.4, res=16)
    whole = StaticStage(cfg, None, guidance, seed=5, progress=False).run()

    saved = {}

    def hook(stage):
        if (stage.phase, stage.step) == stop and not saved:
            saved.update(stage.state_dict())
            raise KeyboardInterrupt

    first = StaticStage(cfg, None, guidance, seed=5, progress=False)
    with pytest.raises(KeyboardInterrupt):
        first.run(hook)
    second = StaticStage(
        cfg, None, guidance, seed=99, progress=False
    )  # seed overwritten by the state
    second.load_state_dict(saved)
    resumed = second.run()
    assert torch.equal(resumed.mesh.vertices, whole.mesh.vertices)
    assert torch.equal(resumed.mesh.faces, whole.mesh.faces)
    assert torch.equal(resumed.mesh.texture, whole.mesh.texture)
    assert torch.equal(resumed.static_jacobians, whole.static_jacobians)
    assert resumed.history == whole.history


def test_view_ranges_are_checked():
    with pytest.raises(ConfigError, match="low <= high"):
        apply_overrides(StaticStageConfig(), ["views.elevation_range=30,0"])
    with pytest.raises(ConfigError, match="out of range"):
        apply_overrides(StaticStageConfig(), ["marching_cubes.resolution=4"])
