"""Built-in 4D scenes: one welded textured mesh each, with ground truth of the stated kind."""

from __future__ import annotations

import pytest
import torch

from textmesh4d.dynamic.scenes import SCENES, load_scene, scene_from_mesh
from textmesh4d.errors import ConfigError
from textmesh4d.geometry import primitives
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.operators import connected_components


def _distances(p: torch.Tensor) -> torch.Tensor:
    return (p[:, None] - p[None]).norm(dim=-1)


@pytest.mark.parametrize("name", SCENES)
def test_scene_is_one_textured_piece_with_moving_ground_truth(name):
    scene = load_scene(name, 6)
    mesh = scene.mesh
    v, f = mesh.vertices, mesh.faces
    assert scene.gt_frames.shape == (6, v.shape[0], 3)
    assert bool(torch.isfinite(scene.gt_frames).all())
    labels = connected_components(f, v.shape[0])
    assert int(labels.max()) == 0  # welded: one component for the Poisson solve
    assert torch.unique(f).numel() == v.shape[0]  # no loose vertices
    assert mesh.uvs is not None and mesh.uv_faces.shape == f.shape
    assert float(mesh.uvs.min()) >= 0.0 and float(mesh.uvs.max()) <= 1.0
    assert mesh.texture.ndim == 3 and mesh.texture.shape[-1] == 3
    assert float(mesh.texture.std()) > 0.05  # a pattern, not a flat color
    # fits the reference views: centered, longest side about 1.1
    extent = v.max(0).values - v.min(0).values
    assert 0.8 < float(extent.max()) < 1.2
    assert float(((v.max(0).values + v.min(0).values) / 2).abs().max()) < 0.05
    assert float((scene.gt_frames - v).abs().max()) > 0.02  # it moves
    # reference cameras look at the origin: it projects to the image center
    cams = scene.cameras(32)
    uv, depth = cams.project(torch.zeros(1, 3))
    torch.testing.assert_close(uv, torch.full_like(uv, 16.0), atol=1e-4, rtol=0)
    assert bool((depth > 0).all())


def test_flag_pole_is_rigid_and_cloth_waves():
    scene = load_scene("flag", 8)
    v, frames = scene.mesh.vertices, scene.gt_frames
    moving = (frames - v).norm(dim=-1).amax(0) > 1e-6
    # the pole is the thin vertical part at min X; it stays exactly where it is
    pole = v[:, 0] < float(v[:, 0].min()) + 0.051
    assert not bool(moving[pole].any())
    assert bool(moving[~pole].all())
    # the cloth moves only across its plane (Z), lengthwise along X it is a wave
    torch.testing.assert_close(frames[..., :2], v[:, :2].expand_as(frames[..., :2]))


def test_flapping_wings_turn_rigidly_about_their_hinges():
    scene = load_scene("flapping", 6)
    v, frames = scene.mesh.vertices.double(), scene.gt_frames.double()
    body = v[:, 0].abs() <= 0.09 + 1e-6
    for side in (1.0, -1.0):
        wing = (side * v[:, 0] > 0.09 + 1e-6) | (
            body & (side * v[:, 0] >= 0.09 - 1e-6) & (v[:, 1].abs() < 1e-6)
        )
        rest_d = _distances(v[wing])
        for i in range(frames.shape[0]):
            torch.testing.assert_close(_distances(frames[i][wing]), rest_d, atol=1e-5, rtol=0)
    # the body only bobs: the same vertical offset for all its vertices
    offset = frames[:, body] - v[body]
    torch.testing.assert_close(offset, offset[:, :1].expand_as(offset), atol=1e-6, rtol=0)
    assert float(offset[..., 1].abs().max()) > 0.01


def test_tube_bend_keeps_lengths_on_its_neutral_line():
    scene = load_scene("tube", 6)
    v, frames = scene.mesh.vertices.double(), scene.gt_frames.double()
    # the neutral line of a bend toward +X: the side vertices with x = 0 and z > 0
    line = (v[:, 0].abs() < 1e-6) & (v[:, 2] > 0.1)
    order = torch.argsort(v[line, 1])
    rest = v[line][order]
    rest_seg = (rest[1:] - rest[:-1]).norm(dim=-1)
    for i in range(frames.shape[0]):
        seg = (frames[i][line][order][1:] - frames[i][line][order][:-1]).norm(dim=-1)
        torch.testing.assert_close(seg, rest_seg, atol=1e-3 * float(rest_seg[0]), rtol=0)
    # the base ring stays, the top leans over
    base = v[:, 1] < float(v[:, 1].min()) + 1e-6
    torch.testing.assert_close(
        frames[:, base], v[base].expand(frames.shape[0], -1, -1), atol=1e-6, rtol=0
    )


def test_scene_from_mesh_normalizes_and_textures_any_mesh():
    v, f = primitives.icosphere(2, radius=3.0)
    scene = scene_from_mesh(Mesh(v + 5.0, f), "twist", num_frames=4)
    mesh = scene.mesh
    extent = mesh.vertices.max(0).values - mesh.vertices.min(0).values
    assert abs(float(extent.max()) - 1.0) < 1e-5
    torch.testing.assert_close(mesh.normalization.undo(mesh.vertices), v + 5.0, atol=1e-5, rtol=0)
    assert mesh.texture is not None and mesh.uv_faces.shape == f.shape
    assert scene.gt_frames.shape == (4, v.shape[0], 3)


def test_unknown_scene_is_a_config_error():
    with pytest.raises(ConfigError):
        load_scene("teapot", 4)
    with pytest.raises(ConfigError):
        load_scene("flag", 0)
