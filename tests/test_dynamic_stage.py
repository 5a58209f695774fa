"""The dynamic stage: recovering a known bend, skipping non-finite steps, Var-A, export smoke test."""

from __future__ import annotations

import pytest
import torch

from textmesh4d.config import apply_overrides
from textmesh4d.dynamic.motions import apply_motion
from textmesh4d.dynamic.stage import DynamicStage, DynamicStageConfig
from textmesh4d.errors import ConfigError
from textmesh4d.geometry import primitives
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.metrics import MetricsConfig, sequence_metrics
from textmesh4d.guidance.base import Guidance, GuidanceInput, GuidanceOutput
from textmesh4d.guidance.reference import ReferenceGuidance
from textmesh4d.render import Cameras

NUM_FRAMES = 3


def _plane(n: int = 8) -> Mesh:
    """A tessellated unit plane in XY with a checker texture."""
    v, f, uv, uvf = primitives.grid_uv(n, n, 1.0, 1.0)
    i = torch.arange(32)
    checker = ((i[:, None] // 4 + i[None, :] // 4) % 2).float()[..., None]
    texture = (0.1 + checker * torch.tensor([0.8, 0.6, 0.1])).contiguous()
    return Mesh(v, f, uv, uvf, texture)


def _reference(mesh: Mesh, gt: torch.Tensor, res: int = 32) -> ReferenceGuidance:
    cams = Cameras.orbit(
        torch.full((4,), 20.0), torch.tensor([-60.0, -20.0, 20.0, 60.0]), 2.0, 40.0, (res, res)
    )
    return ReferenceGuidance.from_sequence(
        gt, mesh.faces, cams, uvs=mesh.uvs, uv_faces=mesh.uv_faces, texture=mesh.texture
    )


def _chamfer(frames, mesh, gt) -> float:
    cfg = MetricsConfig(num_samples=2000, self_intersections=False)
    return sequence_metrics(frames, mesh.vertices, mesh.faces, gt, config=cfg)["chamfer_mean"]


def test_recovers_a_known_bend_from_noise_free_reference():
    mesh = _plane()
    gt = apply_motion(mesh.vertices, "bend", NUM_FRAMES, 0.8, axis=0, direction=2)
    cfg = DynamicStageConfig(num_frames=NUM_FRAMES, steps=45, resolution=32, views_per_step=2)
    result = DynamicStage(mesh, _reference(mesh, gt), cfg).run(progress=False)
    rest = _chamfer(mesh.vertices.expand(NUM_FRAMES, -1, -1), mesh, gt)
    fitted = _chamfer(result.frames, mesh, gt)
    # the static plane is ~3e-2 (squared Chamfer) from the bent one; the fit gets below 1.5e-3
    assert rest > 2e-2
    assert fitted < 1.5e-3
    assert result.skipped_steps == 0 and len(result.history) == 45
    assert result.frames.shape == (NUM_FRAMES, mesh.num_vertices, 3)
    assert {"guidance", "gsr", "lsr", "smooth", "dof", "total"} <= set(result.history[-1])


class _NanAt(Guidance):
    """Wraps a guidance; on the listed steps its loss (``"loss"``) or only its gradient (``"grad"``) is NaN."""

    modality = "video"

    def __init__(self, inner: Guidance, steps: dict[int, str]) -> None:
        self.inner, self.steps = inner, steps

    def propose_cameras(self, step, batch, generator=None):
        return self.inner.propose_cameras(step, batch, generator)

    def __call__(self, inputs: GuidanceInput) -> GuidanceOutput:
        out = self.inner(inputs)
        kind = self.steps.get(inputs.step)
        if kind == "loss":
            return GuidanceOutput(out.loss * float("nan"), out.logs)
        if kind == "grad":
            return GuidanceOutput(
                out.loss + _NanGradient.apply(inputs.frames).sum() * 0.0, out.logs
            )
        return out


class _NanGradient(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        return torch.full_like(grad, float("nan"))


@pytest.mark.parametrize("deformation", ["jacobian", "vertex"])
def test_non_finite_steps_are_skipped_without_touching_parameters(deformation):
    mesh = _plane(4)
    gt = apply_motion(mesh.vertices, "bend", NUM_FRAMES, 0.8, axis=0, direction=2)
    guidance = _NanAt(_reference(mesh, gt, 16), {1: "loss", 2: "grad"})
    cfg = DynamicStageConfig(num_frames=NUM_FRAMES, steps=4, resolution=16, deformation=deformation)
    stage = DynamicStage(mesh, guidance, cfg)

    def snapshot():
        params = [p.detach().clone() for p in stage.parameters]
        moments = [
            {k: v.clone() if torch.is_tensor(v) else v for k, v in s.items()}
            for s in stage.optimizer.state.values()
        ]
        return params, moments

    assert stage.step(0)["skipped"] == 0.0
    before = snapshot()
    for step in (1, 2):
        record = stage.step(step)
        assert record["skipped"] == 1.0
        after = snapshot()
        for a, b in zip(before[0], after[0]):
            assert torch.equal(a, b)
        for sa, sb in zip(before[1], after[1]):
            assert sa.keys() == sb.keys() and all(
                torch.equal(torch.as_tensor(sa[k]), torch.as_tensor(sb[k])) for k in sa
            )
    assert stage.step(3)["skipped"] == 0.0
    assert any(not torch.equal(a, p.detach()) for a, p in zip(before[0], stage.parameters))

    # the loop counts them
    stage = DynamicStage(mesh, guidance, cfg)
    assert stage.run(progress=False).skipped_steps == 2


def test_vertex_deformation_has_offsets_and_no_gsr():
    mesh = _plane(4)
    gt = apply_motion(mesh.vertices, "wave", NUM_FRAMES, 0.1)
    cfg = DynamicStageConfig(num_frames=NUM_FRAMES, steps=3, resolution=16, deformation="vertex")
    result = DynamicStage(mesh, _reference(mesh, gt, 16), cfg).run(progress=False)
    assert result.field is None and result.vertex_offsets.shape == (
        NUM_FRAMES,
        mesh.num_vertices,
        3,
    )
    torch.testing.assert_close(result.frames, mesh.vertices + result.vertex_offsets)
    assert "gsr" not in result.history[-1] and "lsr" in result.history[-1]


def test_switches_drop_terms_and_ranges_are_checked():
    mesh = _plane(4)
    gt = apply_motion(mesh.vertices, "wave", NUM_FRAMES, 0.1)
    cfg = DynamicStageConfig(
        num_frames=NUM_FRAMES, steps=1, resolution=16, use_gsr=False, use_lsr=False, use_dof=False
    )
    terms = DynamicStage(mesh, _reference(mesh, gt, 16), cfg).run(progress=False).history[0]
    assert "gsr" not in terms and "lsr" not in terms and "dof" not in terms and "smooth" in terms
    with pytest.raises(ConfigError):
        apply_overrides(DynamicStageConfig(), ["elevation_range=(30,0)"])
    with pytest.raises(ConfigError):
        apply_overrides(DynamicStageConfig(), ["deformation=mesh"])
    with pytest.raises(ConfigError):
        apply_overrides(DynamicStageConfig(), ["lr_jacobians=0"])


def test_two_steps_on_a_tiny_mesh_export_and_read_back(tmp_path):
    from textmesh4d.export import MeshSequence, read_sequence, write_all

    mesh = _plane(3)
    gt = apply_motion(mesh.vertices, "twist", NUM_FRAMES, 0.5)
    cfg = DynamicStageConfig(num_frames=NUM_FRAMES, steps=2, resolution=16)
    result = DynamicStage(mesh, _reference(mesh, gt, 16), cfg).run(progress=False)
    assert len(result.history) == 2 and not torch.equal(
        result.frames, mesh.vertices.expand_as(result.frames)
    )
    paths = write_all(MeshSequence(mesh, result.frames, fps=8.0), tmp_path, formats=("glb", "obj"))
    for fmt in ("glb", "obj"):
        back = read_sequence(paths[fmt])
        torch.testing.assert_close(back.frames, result.frames, atol=1e-5, rtol=0)


@pytest.mark.parametrize("deformation", ["jacobian", "vertex"])
def test_a_stage_restored_from_its_state_continues_exactly(deformation):
    # 4 steps in one go equal 2 steps, state_dict, a freshly built stage, load, 2 more steps
    mesh = _plane(4)
    gt = apply_motion(mesh.vertices, "bend", NUM_FRAMES, 0.3)
    cfg = DynamicStageConfig(num_frames=NUM_FRAMES, steps=4, resolution=16, deformation=deformation)

    def build() -> DynamicStage:
        return DynamicStage(mesh, _reference(mesh, gt, 16), cfg)

    whole = build()
    for i in range(4):
        whole.step(i)
    first = build()
    for i in range(2):
        first.step(i)
    state = first.state_dict()
    second = build()
    second.load_state_dict(state)
    for i in range(2, 4):
        second.step(i)
    for a, b in zip(whole.parameters, second.parameters):
        assert torch.equal(a, b)
    assert not torch.equal(whole.parameters[0], build().parameters[0])  # the steps did move it
