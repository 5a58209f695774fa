"""Var-B, the rigged deformation: skinning weights, identity and rigid motion, fitting, resume."""

from __future__ import annotations

import io

import pytest
import torch

from textmesh4d.dynamic.motions import apply_motion
from textmesh4d.dynamic.rig import RigDeformation
from textmesh4d.dynamic.stage import DynamicStage, DynamicStageConfig
from textmesh4d.errors import ConfigError, MeshError
from textmesh4d.geometry import primitives
from textmesh4d.geometry.jacobian_field import rotation_6d_to_matrix
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.sampling import farthest_point_sampling
from textmesh4d.geometry.skinning import heat_skinning_weights
from textmesh4d.guidance.reference import ReferenceGuidance
from textmesh4d.render import Cameras


def _plane(n: int = 8) -> Mesh:
    v, f, uv, uvf = primitives.grid_uv(n, n, 1.0, 1.0)
    i = torch.arange(32)
    checker = ((i[:, None] // 4 + i[None, :] // 4) % 2).float()[..., None]
    return Mesh(v, f, uv, uvf, (0.1 + checker * torch.tensor([0.8, 0.6, 0.1])).contiguous())


def test_farthest_point_sampling_spreads_the_picks():
    # the four corners of a square grid come first, in a fixed order
    x, y = torch.meshgrid(torch.arange(5.0), torch.arange(5.0), indexing="ij")
    points = torch.stack([x.flatten(), y.flatten(), torch.zeros(25)], -1)
    picks = farthest_point_sampling(points, 5)
    assert set(picks[:4].tolist()) == {0, 4, 20, 24}
    assert picks[4] == 12  # then the centre
    with pytest.raises(MeshError):
        farthest_point_sampling(points, 26)


@pytest.mark.parametrize("falloff,influences", [(1.0, 4), (0.5, 2), (2.0, 8)])
def test_heat_weights_are_a_sparse_nonnegative_partition_of_unity(falloff, influences):
    mesh = _plane(10)
    handles = farthest_point_sampling(mesh.vertices, 12)
    w = heat_skinning_weights(mesh.vertices, mesh.faces, handles, falloff, influences)
    assert w.shape == (mesh.num_vertices, 12) and w.dtype == mesh.vertices.dtype
    assert bool((w >= 0).all())
    torch.testing.assert_close(w.sum(1), torch.ones(mesh.num_vertices), rtol=0, atol=1e-6)
    assert int((w > 0).sum(1).max()) <= influences
    # each handle dominates at its own vertex
    assert torch.equal(w[handles].argmax(1), torch.arange(12))


def test_heat_weights_fall_off_with_distance_and_widen_with_falloff():
    mesh = _plane(12)
    handles = torch.tensor([0, mesh.num_vertices - 1])  # two opposite corners
    v = mesh.vertices
    narrow = heat_skinning_weights(v, mesh.faces, handles, 0.3, 2)
    wide = heat_skinning_weights(v, mesh.faces, handles, 3.0, 2)
    d0, d1 = (v - v[0]).norm(dim=1), (v - v[-1]).norm(dim=1)
    # each side belongs to its own handle; a larger falloff blends more across the middle
    assert bool((narrow[d0 < d1 - 0.1, 0] > 0.5).all())
    assert bool((narrow[d1 < d0 - 0.1, 1] > 0.5).all())
    blend = lambda w: (w.min(1).values).mean()  # noqa: E731
    assert blend(wide) > blend(narrow) + 0.05


def test_a_component_without_a_handle_follows_the_nearest_handle():
    a, b = _plane(4), _plane(4)
    v = torch.cat([a.vertices, b.vertices + torch.tensor([3.0, 0.0, 0.0])])
    f = torch.cat([a.faces, b.faces + a.num_vertices])
    w = heat_skinning_weights(v, f, torch.tensor([0, 5]), 1.0, 4)  # both handles on part a
    torch.testing.assert_close(w.sum(1), torch.ones(len(v)), rtol=0, atol=1e-6)
    far = w[a.num_vertices :]
    nearest = torch.cdist(v[a.num_vertices :], v[[0, 5]]).argmin(1)
    assert torch.equal(far.argmax(1), nearest) and bool((far.max(1).values == 1).all())


def test_identity_transforms_reproduce_the_canonical_mesh_exactly():
    mesh = _plane(8)
    rig = RigDeformation(mesh.vertices, mesh.faces, 3, 9)
    assert torch.equal(rig(), mesh.vertices.expand(3, -1, -1))


def test_one_handle_moves_the_mesh_rigidly():
    mesh = _plane(6)
    v = mesh.vertices.double()
    rig = RigDeformation(v, mesh.faces, 2, 1)
    assert torch.equal(rig.weights, torch.ones(len(v), 1, dtype=v.dtype))
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        rig.rotations.copy_(torch.randn(2, 1, 6, generator=g, dtype=v.dtype))
        rig.translations.copy_(torch.randn(2, 1, 3, generator=g, dtype=v.dtype))
    rot = rotation_6d_to_matrix(rig.rotations.detach())[:, 0]
    pivot = rig.pivots[0]
    want = (v - pivot) @ rot.mT + pivot + rig.translations.detach()[:, 0, None]
    torch.testing.assert_close(rig(), want)
    for frame in rig().detach():
        torch.testing.assert_close(torch.cdist(frame, frame), torch.cdist(v, v))


def test_too_many_handles_is_a_config_error():
    mesh = _plane(3)
    with pytest.raises(ConfigError, match="rig_handles"):
        RigDeformation(mesh.vertices, mesh.faces, 2, mesh.num_vertices + 1)


def _reference(mesh: Mesh, gt: torch.Tensor, res: int = 24) -> ReferenceGuidance:
    cams = Cameras.orbit(
        torch.full((4,), 20.0), torch.tensor([-60.0, -20.0, 20.0, 60.0]), 2.0, 40.0, (res, res)
    )
    return ReferenceGuidance.from_sequence(
        gt, mesh.faces, cams, uvs=mesh.uvs, uv_faces=mesh.uv_faces, texture=mesh.texture
    )


def test_the_rig_fits_a_known_motion_and_lowers_the_loss():
    mesh = _plane(6)
    gt = apply_motion(mesh.vertices, "bend", 3, 0.6, axis=0, direction=2)
    cfg = DynamicStageConfig(
        num_frames=3, steps=25, resolution=24, deformation="rig", rig_handles=8
    )
    stage = DynamicStage(mesh, _reference(mesh, gt), cfg)
    result = stage.run(progress=False)
    first, last = result.history[0], result.history[-1]
    assert {"guidance", "lsr", "smooth", "dof"} <= set(last) and "gsr" not in last
    assert last["guidance"] < 0.5 * first["guidance"]
    assert result.rig is stage.rig and result.field is None and result.vertex_offsets is None
    err = lambda f: float((f - gt).norm(dim=-1).mean())  # noqa: E731
    assert err(result.frames) < 0.7 * err(mesh.vertices.expand_as(gt))  # 0.49 measured


def test_a_rig_stage_restored_from_its_state_continues_exactly():
    mesh = _plane(4)
    gt = apply_motion(mesh.vertices, "bend", 3, 0.3)
    cfg = DynamicStageConfig(num_frames=3, steps=4, resolution=16, deformation="rig", rig_handles=5)

    def build() -> DynamicStage:
        return DynamicStage(mesh, _reference(mesh, gt, 16), cfg)

    whole = build()
    for i in range(4):
        whole.step(i)
    first = build()
    for i in range(2):
        first.step(i)
    # through the pipeline's checkpoint format: torch.save, read back with weights_only
    buffer = io.BytesIO()
    torch.save(first.state_dict(), buffer)
    buffer.seek(0)
    second = build()
    second.load_state_dict(torch.load(buffer, weights_only=True))
    for i in range(2, 4):
        second.step(i)
    for a, b in zip(whole.parameters, second.parameters):
        assert torch.equal(a, b)
    assert not torch.equal(whole.rig.translations, build().rig.translations)
