"""UV atlas and texture baking: a known color field comes back from the texture, seams included."""

from __future__ import annotations

import pytest
import torch

from textmesh4d.geometry.primitives import icosphere, torus
from textmesh4d.render.camera import Cameras
from textmesh4d.render.renderer import render
from textmesh4d.static.texture import (
    TextureConfig,
    bake_texture,
    dilate,
    rasterize_uv,
    sample_texture,
    uv_atlas,
)


def field(p: torch.Tensor) -> torch.Tensor:
    """A smooth color field with different frequencies per channel, in [0, 1]."""
    return 0.5 + 0.5 * torch.sin(torch.stack([3 * p[:, 0] + 1, 4 * p[:, 1], 5 * p[:, 2] + 2], -1))


def seam_samples(vertices, faces, uvs, uv_faces, per_edge: int = 8):
    """Surface points on seam edges (both sides of the cut) with the UVs of each side."""
    edges = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    uv_edges = torch.cat([uv_faces[:, [0, 1]], uv_faces[:, [1, 2]], uv_faces[:, [2, 0]]])
    key = edges.sort(1).values
    order = (key[:, 0] * len(vertices) + key[:, 1]).argsort()
    a, b = order.view(-1, 2).T  # twin half-edges (closed manifold meshes)
    seam = ~((uv_edges[a, 0] == uv_edges[b, 1]) & (uv_edges[a, 1] == uv_edges[b, 0]))
    chosen = torch.cat([a[seam], b[seam]]).repeat(per_edge)
    t = torch.rand(len(chosen), 1, generator=torch.Generator().manual_seed(0))
    points = vertices[edges[chosen, 0]] * (1 - t) + vertices[edges[chosen, 1]] * t
    uv = uvs[uv_edges[chosen, 0]] * (1 - t) + uvs[uv_edges[chosen, 1]] * t
    return points, uv, int(seam.sum())


def interior_samples(vertices, faces, uvs, uv_faces, n=4000):
    g = torch.Generator().manual_seed(1)
    face = torch.randint(len(faces), (n,), generator=g)
    bary = torch.rand(n, 3, generator=g)
    bary = bary / bary.sum(1, keepdim=True)
    points = (bary[..., None] * vertices[faces[face]]).sum(1)
    uv = (bary[..., None] * uvs[uv_faces[face]]).sum(1)
    return points, uv


@pytest.mark.parametrize(
    "mesh", [icosphere(3, 0.5), torus(32, 16, 0.5, 0.2)], ids=["sphere", "torus"]
)
def test_baked_texture_reproduces_the_field_inside_and_on_seams(mesh):
    vertices, faces = mesh
    cfg = TextureConfig(resolution=256, padding=4)
    uvs, uv_faces = uv_atlas(vertices, faces, cfg)
    texture, mask = bake_texture(vertices, faces, uvs, uv_faces, field, cfg)
    assert texture.shape == (256, 256, 3) and mask.any()
    points, uv = interior_samples(vertices, faces, uvs, uv_faces)
    err = (sample_texture(texture, uv) - field(points)).abs()
    assert err.mean() < 2e-3 and err.max() < 0.01  # measured: 1e-4 and 5.6e-3
    points, uv, seams = seam_samples(vertices, faces, uvs, uv_faces)
    assert seams > 50
    err = (sample_texture(texture, uv) - field(points)).abs()
    assert err.max() < 0.01  # measured 6e-3 (sphere and torus)

    # the same lookups without the seam margin and the dilation read the empty atlas
    bare = TextureConfig(resolution=256, padding=0, seam_margin=0.0)
    texture_bare, _ = bake_texture(vertices, faces, uvs, uv_faces, field, bare)
    assert (sample_texture(texture_bare, uv) - field(points)).abs().max() > 0.1


def test_atlas_keeps_faces_and_gives_each_face_its_own_texels():
    vertices, faces = icosphere(2, 0.5)
    cfg = TextureConfig(resolution=128, padding=2, seam_margin=0.0)
    uvs, uv_faces = uv_atlas(vertices, faces, cfg)
    assert uv_faces.shape == faces.shape
    assert uvs.min() >= 0 and uvs.max() <= 1
    # every texel center inside some face is inside exactly one: charts do not overlap
    face, _, dist = rasterize_uv(uvs, uv_faces, 128, margin=0.0)
    covered = face >= 0
    assert covered.sum() > 0.3 * 128 * 128
    assert torch.equal(dist[covered], torch.zeros(int(covered.sum()), dtype=dist.dtype))
    assert len(torch.unique(face[covered])) == len(faces)


def test_dilation_averages_filled_neighbours():
    tex = torch.zeros(5, 5, 1)
    mask = torch.zeros(5, 5, dtype=torch.bool)
    tex[2, 2], tex[2, 3] = 1.0, 3.0
    mask[2, 2] = mask[2, 3] = True
    out, reached = dilate(tex, mask, 1)
    assert out[1, 2, 0] == 2.0 and out[2, 1, 0] == 1.0 and out[2, 4, 0] == 3.0
    assert reached.sum() == 12 and out[2, 2, 0] == 1.0
    assert not reached[0].any()


def test_rendered_textured_mesh_matches_the_field_colors():
    # what a viewer shows: the project renderer samples the baked texture through the UVs
    vertices, faces = icosphere(3, 0.5)
    cfg = TextureConfig(resolution=256, padding=4)
    uvs, uv_faces = uv_atlas(vertices, faces, cfg)
    texture, _ = bake_texture(vertices, faces, uvs, uv_faces, field, cfg)
    cams = Cameras.orbit(
        torch.tensor([20.0, -40.0]), torch.tensor([30.0, 250.0]), 2.0, 40.0, (48, 48)
    )
    out = render(
        vertices, faces, cams, uvs=uvs, uv_faces=uv_faces, texture=texture, antialias=False
    )
    # the surface point of each covered pixel, from a second render with positions as colors
    shifted = render(
        vertices,
        faces,
        cams,
        vertex_colors=vertices + 1.0,
        antialias=False,
        background=(0.0, 0.0, 0.0),
    )
    inside = out.alpha[..., 0] > 0.999
    points = shifted.rgb[inside] - 1.0
    err = (out.rgb[inside] - field(points)).abs()
    assert inside.sum() > 1000
    assert err.mean() < 0.01
