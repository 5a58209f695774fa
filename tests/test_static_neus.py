"""NeuS fields and volume rendering: encodings, geometric init, rays, the NeuS alpha, fitting known shapes."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from textmesh4d.geometry.metrics import chamfer_distance
from textmesh4d.geometry.primitives import icosphere, torus
from textmesh4d.geometry.sampling import interpolate_points, sample_surface
from textmesh4d.guidance.reference import ReferenceGuidance, ReferenceGuidanceConfig
from textmesh4d.render.camera import Cameras
from textmesh4d.static.marching_cubes import extract_mesh
from textmesh4d.static.neus import (
    HashGridConfig,
    HashGridEncoding,
    NeuS,
    NeuSConfig,
    camera_rays,
)
from textmesh4d.static.stage import StaticStage, StaticStageConfig


def test_hash_grid_dense_level_is_trilinear_interpolation_of_its_table():
    # one level small enough to be indexed densely: the encoding must equal trilinear
    # interpolation of the table laid out as a (res+1)³ grid (grid_sample, align_corners)
    cfg = HashGridConfig(levels=1, features_per_level=3, log2_hashmap_size=12, base_resolution=7)
    enc = HashGridEncoding(cfg)
    res = enc.resolutions[0]
    assert enc.sizes[0] == (res + 1) ** 3
    with torch.no_grad():
        enc.tables[0].normal_()
    u = torch.rand(500, 3)
    grid = enc.tables[0].detach().reshape(res + 1, res + 1, res + 1, 3).permute(3, 0, 1, 2)[None]
    # grid_sample's (x, y, z) index the last three dims (W, H, D) = our (z, y, x)
    ref = F.grid_sample(grid, (u * 2 - 1).flip(-1)[None, :, None, None, :], align_corners=True)
    ref = ref[0, :, :, 0, 0].T
    assert torch.allclose(enc(u), ref, atol=1e-5)


def test_hash_grid_gradient_matches_finite_differences():
    enc = HashGridEncoding(
        HashGridConfig(levels=3, features_per_level=2, log2_hashmap_size=6, base_resolution=4)
    )
    enc = enc.double()
    with torch.no_grad():
        for table in enc.tables:
            table.normal_()
    # points away from cell faces, where the interpolation is smooth
    u = (torch.rand(8, 3, dtype=torch.float64) * 0.6 + 0.2).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: enc(x), (u,), eps=1e-6, atol=1e-5)
    hashed = [s < (r + 1) ** 3 for s, r in zip(enc.sizes, enc.resolutions)]
    assert any(hashed), "the test must exercise a hashed level"


def test_geometric_init_is_the_sphere_sdf_in_the_wide_relu_limit():
    # NeuS's initialization gives ‖x‖ − r in expectation over the weights; a wide layer with
    # a near-ReLU Softplus makes it so up to sampling noise
    torch.manual_seed(0)
    cfg = NeuSConfig()
    cfg.encoding.kind = "frequency"
    cfg.sdf.hidden, cfg.sdf.layers, cfg.sdf.softplus_beta, cfg.sdf.sphere_init_radius = (
        4096,
        1,
        1e4,
        0.5,
    )
    model = NeuS(cfg)
    dirs = F.normalize(torch.randn(64, 3), dim=-1)
    radii = torch.linspace(0.0, 0.95, 96)
    pts = (dirs[:, None] * radii[None, :, None]).reshape(-1, 3)
    sdf, grad, _ = model.sdf_and_gradient(pts, create_graph=False)
    crossing = radii[(sdf.reshape(64, 96) > 0).float().argmax(1)]
    assert (crossing - 0.5).abs().max() < 0.03
    far = pts.norm(dim=-1) > 0.2
    assert (grad[far].norm(dim=-1) - 1).abs().max() < 0.06
    # the default (narrow) network keeps the sign pattern of a sphere
    small = NeuS(NeuSConfig())
    with torch.no_grad():
        assert (small.sdf(torch.zeros(1, 3)) < 0).all()
        assert (small.sdf(dirs * 0.95) > 0).all()


def test_inverse_std_starts_at_exp_3():
    assert math.isclose(float(NeuS(NeuSConfig()).inv_s().detach()), math.exp(3.0), rel_tol=1e-6)


def test_checkpointed_training_render_equals_the_whole_render_and_its_gradients():
    """Chunks with recomputed activations: the same jitter, values and parameter gradients."""

    def run(train_chunk: int):
        torch.manual_seed(0)
        cfg = NeuSConfig()
        cfg.encoding.hashgrid.levels, cfg.encoding.hashgrid.log2_hashmap_size = 4, 10
        cfg.sdf.hidden = cfg.color.hidden = 16
        cfg.render.num_samples, cfg.render.train_chunk_rays = 16, train_chunk
        model = NeuS(cfg).double()
        model.update_occupancy()
        cams = Cameras.orbit(15.0, torch.tensor([0.0, 120.0]), 2.2, 40.0, (12, 12))
        generator = torch.Generator().manual_seed(3)
        out = model.render(cams.to(dtype=torch.float64), torch.ones(3), step=5, generator=generator)
        loss = (out.rgb * torch.linspace(0, 1, 3, dtype=torch.float64)).sum() + out.eikonal
        grads = torch.autograd.grad(loss, list(model.parameters()), allow_unused=True)
        return out, grads, torch.rand(1, generator=generator)

    whole, whole_grads, whole_next = run(0)
    chunked, chunked_grads, chunked_next = run(100)  # 288 rays: chunks of 100, 100, 88
    assert whole.samples == chunked.samples > 0
    for name in ("rgb", "normal", "opacity", "depth"):
        torch.testing.assert_close(
            getattr(chunked, name), getattr(whole, name), rtol=1e-12, atol=1e-12
        )
    torch.testing.assert_close(chunked.eikonal, whole.eikonal, rtol=1e-12, atol=1e-12)
    assert torch.equal(chunked_next, whole_next)  # the generator advanced the same way
    assert any(g is not None and g.abs().sum() > 0 for g in whole_grads)
    for a, b in zip(chunked_grads, whole_grads):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)


def test_camera_rays_pass_through_pixel_centers():
    cams = Cameras.orbit(
        torch.tensor([10.0, -30.0]), torch.tensor([20.0, 200.0]), 2.5, 35.0, (6, 9)
    )
    origins, dirs = camera_rays(cams)
    assert torch.allclose(dirs.norm(dim=-1), torch.ones(2, 6, 9))
    points = (origins + 1.7 * dirs).reshape(2, -1, 3)
    uv, depth = cams.project(points)
    rows, cols = torch.meshgrid(torch.arange(6) + 0.5, torch.arange(9) + 0.5, indexing="ij")
    expected = torch.stack([cols, rows], -1).reshape(1, -1, 2).expand(2, -1, -1)
    assert torch.allclose(uv, expected, atol=1e-4)
    assert (depth > 0).all()


class _PlaneNeuS(NeuS):
    """NeuS with an analytic field: the plane z = z0 (sdf = z − z0), constant color."""

    z0 = 0.1
    rgb = (0.2, 0.5, 0.9)

    def sdf_and_gradient(self, x, create_graph):
        sdf = x[:, 2] - self.z0
        grad = torch.zeros_like(x)
        grad[:, 2] = 1.0
        return sdf, grad, x

    def color(self, x, features=None):
        return torch.tensor(self.rgb, dtype=x.dtype).expand(len(x), 3)


def test_neus_alpha_renders_a_plane_at_its_depth_with_full_opacity():
    cfg = NeuSConfig()
    cfg.render.num_samples, cfg.render.cos_anneal_end_steps = 512, 0
    model = _PlaneNeuS(cfg)
    with torch.no_grad():
        model.variance.fill_(0.5)  # inv_s = e^5 ≈ 148: a sharp surface
    # rays coming from outside (z > z0) toward the solid half-space z < z0
    origins = torch.tensor([[0.0, 0.0, 0.9], [0.3, -0.2, 0.9]])
    dirs = F.normalize(torch.tensor([[0.0, 0.0, -1.0], [0.1, 0.2, -1.0]]), dim=-1)
    bg = torch.tensor([1.0, 1.0, 1.0])
    out = model.render_rays(origins, dirs, bg, step=0)
    hit = (model.z0 - origins[:, 2]) / dirs[:, 2]  # distance to the plane
    assert torch.allclose(out.opacity[:, 0], torch.ones(2), atol=1e-3)
    # unbiased: the weight peaks at the zero crossing
    assert torch.allclose(out.depth[:, 0], hit, atol=0.01)
    expected = out.opacity * torch.tensor(model.rgb) + (1 - out.opacity) * bg
    assert torch.allclose(out.rgb, expected, atol=1e-6)
    # rays that miss the bounding sphere show the background only
    miss = model.render_rays(
        torch.tensor([[0.0, 2.0, -3.0]]), torch.tensor([[0.0, 0.0, 1.0]]), bg, step=0
    )
    assert miss.opacity.item() == 0.0 and torch.equal(miss.rgb, bg[None])


def _targets(vertices, faces, views: int, res: int) -> ReferenceGuidance:
    """Reference images of a mesh colored by position, rendered by the project renderer."""
    elevation = torch.tensor([30.0, -20.0] * (views // 2))
    cams = Cameras.orbit(elevation, torch.arange(views) * (360.0 / views), 2.2, 40.0, (res, res))
    colors = (vertices * 1.2 + 0.5).clamp(0, 1)
    config = ReferenceGuidanceConfig(reduction="mean", background=(1.0, 1.0, 1.0))
    return ReferenceGuidance.from_sequence(
        vertices[None], faces, cams, vertex_colors=colors, config=config
    )


def _fit_config(steps: int) -> StaticStageConfig:
    cfg = StaticStageConfig()
    cfg.neus.encoding.kind = "frequency"
    cfg.neus.encoding.frequencies = 4
    cfg.neus.sdf.hidden, cfg.neus.color.hidden = 32, 32
    r = cfg.neus.render
    r.bound_radius, r.num_samples, r.occupancy_resolution, r.cos_anneal_end_steps = (
        0.8,
        24,
        32,
        steps // 2,
    )
    r.occupancy_update_every = 8
    o = cfg.optim
    o.steps, o.lambda_3d, o.lambda_2d, o.lambda_eikonal, o.lr_network = steps, 0.0, 1.0, 0.1, 0.01
    cfg.views.views, cfg.views.background = 4, "white"
    cfg.marching_cubes.resolution, cfg.marching_cubes.target_faces = 48, 0
    return cfg


def _surface_points(vertices, faces, n=4000):
    g = torch.Generator().manual_seed(1)
    return interpolate_points(vertices, faces, *sample_surface(vertices, faces, n, generator=g))


@pytest.mark.parametrize(
    ("shape", "steps", "bound"),
    [
        # Chamfer: mean squared distance, both ways summed. The initial field's surface is at
        # 0.18 (sphere) and 0.12 (torus); measured after fitting: 6.9e-4 and 1.45e-3
        ("sphere", 40, 1.0e-3),
        ("torus", 100, 2.0e-3),
    ],
)
def test_neus_fits_a_known_shape_from_reference_images(shape, steps, bound):
    if shape == "sphere":
        vertices, faces = icosphere(3, 0.4)
        vertices = vertices + torch.tensor([0.12, 0.06, 0.0])
    else:
        vertices, faces = torus(48, 24, 0.5, 0.2)
    guidance = _targets(vertices, faces, views=8, res=24)
    stage = StaticStage(_fit_config(steps), None, guidance, progress=False)
    initial, initial_faces, _ = extract_mesh(stage.neus.sdf, 0.8, stage.config.marching_cubes)
    target = _surface_points(vertices, faces)
    before = chamfer_distance(_surface_points(initial, initial_faces), target)
    while stage.step < steps:
        stage.neus_step()
        stage.step += 1
    fitted, fitted_faces, _ = extract_mesh(stage.neus.sdf, 0.8, stage.config.marching_cubes)
    after = chamfer_distance(_surface_points(fitted, fitted_faces), target)
    assert before > 10 * bound
    assert after < bound
