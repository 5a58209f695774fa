"""The render() facade: analytic sphere area and its radius derivative, gradients by finite
differences, batching, shading modes, textures, empty views, and the nvdiffrast parity."""

from __future__ import annotations

import importlib.util
import math

import pytest
import torch

from textmesh4d.errors import RenderError
from textmesh4d.geometry.primitives import icosphere
from textmesh4d.render import Cameras, RenderOutput, nvdiffrast_backend, render

D64 = torch.float64
BACKENDS = [
    "torch",
    pytest.param(
        "numba",
        marks=pytest.mark.skipif(
            importlib.util.find_spec("numba") is None, reason="the compiled CPU path needs numba"
        ),
    ),
]


def sphere_area_px(radius: float, distance: float, focal: float) -> float:
    """Pixel area of a sphere's perspective image: a disk of half-angle asin(r/d)."""
    return math.pi * (focal * math.tan(math.asin(radius / distance))) ** 2


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sphere_area_and_its_radius_derivative_match_the_analytic_projection(dtype, backend):
    v, f = icosphere(4)
    d, res = 2.2, (128, 128)
    cams = Cameras.orbit(torch.tensor([0.0, 35.0]), torch.tensor([0.0, 70.0]), d, 40.0, res).to(
        dtype=dtype
    )
    radius = torch.tensor(0.6, dtype=dtype, requires_grad=True)
    out = render(v.to(dtype) * radius, f, cams, backend=backend)
    area = out.alpha.sum((1, 2, 3))
    focal = float(cams.focal[0, 1])
    expected = sphere_area_px(0.6, d, focal)
    for a in area.tolist():
        assert a == pytest.approx(expected, rel=0.01)
    area.sum().backward()
    r = 0.6
    d_area = math.pi * focal**2 * 2 * r * d**2 / (d**2 - r**2) ** 2  # d/dr of π f² r²/(d² − r²)
    assert float(radius.grad) / 2 == pytest.approx(d_area, rel=0.05)


def _triangle_scene():
    cams = Cameras.orbit(0.0, 0.0, 3.0, 40.0, (20, 24)).to(dtype=D64)
    verts = torch.tensor([[-0.55, -0.43, 0.1], [0.61, -0.37, -0.2], [0.07, 0.52, 0.15]], dtype=D64)
    colors = torch.tensor([[0.9, 0.1, 0.2], [0.2, 0.8, 0.1], [0.1, 0.3, 0.9]], dtype=D64)
    return cams, verts, torch.tensor([[0, 1, 2]]), colors


@pytest.mark.parametrize("backend", BACKENDS)
def test_image_gradient_wrt_vertices_matches_finite_differences_inside_and_at_silhouettes(backend):
    cams, verts, faces, colors = _triangle_scene()
    out = render(verts, faces, cams, vertex_colors=colors, shading="lambert", backend=backend)
    alpha = out.alpha[0, ..., 0]
    interior = (alpha == 1).nonzero()[len((alpha == 1).nonzero()) // 2]
    edge = ((alpha > 0.1) & (alpha < 0.9)).nonzero()
    assert len(edge) > 5
    pixels = [
        tuple(interior.tolist()),
        tuple(edge[0].tolist()),
        tuple(edge[len(edge) // 2].tolist()),
    ]
    eps = 1e-6
    for r, c in pixels:

        def value(v, r=r, c=c):
            out = render(v, faces, cams, vertex_colors=colors, shading="lambert", backend=backend)
            return out.rgb[0, r, c].sum()

        v = verts.clone().requires_grad_(True)
        value(v).backward()
        assert v.grad.abs().max() > 1e-3  # the pixel does depend on the vertices
        for i in range(3):
            for k in range(3):
                dv = torch.zeros_like(verts)
                dv[i, k] = eps
                fd = (value(verts + dv) - value(verts - dv)) / (2 * eps)
                assert float(v.grad[i, k]) == pytest.approx(float(fd), rel=1e-4, abs=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_image_gradient_wrt_texture_and_colors_matches_finite_differences(backend):
    cams, verts, faces, colors = _triangle_scene()
    uvs = torch.tensor([[0.1, 0.1], [0.9, 0.2], [0.4, 0.9]], dtype=D64)
    tex = torch.rand(8, 8, 3, dtype=D64)
    weights = torch.rand(1, 20, 24, 3, dtype=D64)

    def loss(t):
        return (
            render(verts, faces, cams, uvs=uvs, uv_faces=faces, texture=t, backend=backend).rgb
            * weights
        ).sum()

    t = tex.clone().requires_grad_(True)
    loss(t).backward()
    assert t.grad.abs().sum() > 0
    for idx in [(2, 3, 0), (4, 4, 1), (6, 2, 2), (0, 7, 0)]:
        dt = torch.zeros_like(tex)
        dt[idx] = 1e-6
        fd = (loss(tex + dt) - loss(tex - dt)) / 2e-6
        assert float(t.grad[idx]) == pytest.approx(float(fd), rel=1e-6, abs=1e-9)
    c = colors.clone().requires_grad_(True)
    (render(verts, faces, cams, vertex_colors=c, backend=backend).rgb * weights).sum().backward()
    dc = torch.zeros_like(colors)
    dc[1, 2] = 1e-6
    fd = (
        (
            render(verts, faces, cams, vertex_colors=colors + dc, backend=backend).rgb
            - render(verts, faces, cams, vertex_colors=colors - dc, backend=backend).rgb
        )
        * weights
    ).sum() / 2e-6
    assert float(c.grad[1, 2]) == pytest.approx(float(fd), rel=1e-6)


def test_batched_equals_looped():
    v, f = icosphere(2, 0.7)
    frames = torch.stack([v * s + torch.tensor([0.1 * s, 0.0, 0.0]) for s in (0.8, 1.0, 1.2)])
    colors = torch.rand(3, v.shape[0], 3)
    cams = Cameras.orbit(
        torch.tensor([0.0, 20.0, -10.0]), torch.tensor([0.0, 120.0, 250.0]), 2.5, 45.0, (32, 40)
    )
    tex = torch.rand(3, 16, 16, 3)
    uvs = torch.rand(v.shape[0], 2)
    for kwargs in (
        {"vertex_colors": colors, "shading": "lambert"},
        {"uvs": uvs, "texture": tex, "shading": "albedo"},
    ):
        batched = render(frames, f, cams, **kwargs)
        for i in range(3):
            one = {k: (x[i] if isinstance(x, torch.Tensor) else x) for k, x in kwargs.items()}
            one["uvs"] = uvs if "uvs" in kwargs else None
            single = render(frames[i], f, cams[i], **one)
            for name in ("rgb", "alpha", "normal", "depth", "face_id"):
                torch.testing.assert_close(
                    getattr(batched, name)[i], getattr(single, name)[0], atol=1e-5, rtol=0
                )


def test_a_mesh_behind_the_camera_gives_background_and_zero_gradients():
    v, f = icosphere(2, 0.5)
    cams = Cameras.orbit(0.0, 0.0, 2.0, 40.0, (16, 16))
    # the camera looks down −Z from z = 2; the sphere sits at z = 4
    behind = (v + torch.tensor([0.0, 0.0, 4.0])).requires_grad_(True)
    out = render(behind, f, cams, background=(0.2, 0.3, 0.4), shading="lambert")
    torch.testing.assert_close(out.rgb, torch.tensor([0.2, 0.3, 0.4]).expand(1, 16, 16, 3))
    assert out.alpha.sum() == 0 and (out.face_id == -1).all() and out.depth.sum() == 0
    out.rgb.sum().backward()
    assert behind.grad is not None and (behind.grad == 0).all()


def test_shading_modes_on_a_plane_facing_the_camera():
    cams = Cameras.orbit(0.0, 0.0, 2.0, 40.0, (16, 16))
    verts = torch.tensor([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0.0]])
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    colors = torch.tensor([0.8, 0.4, 0.2]).expand(4, 3)
    out = render(verts, faces, cams, vertex_colors=colors, shading="normal")
    torch.testing.assert_close(out.rgb, torch.tensor([0.5, 0.5, 1.0]).expand(1, 16, 16, 3))
    torch.testing.assert_close(out.normal, torch.tensor([0.0, 0.0, 1.0]).expand(1, 16, 16, 3))
    torch.testing.assert_close(out.depth, torch.full((1, 16, 16, 1), 2.0))
    # a light from the camera hits the plane head-on; one 60° off gives cos = ½
    lit = render(verts, faces, cams, vertex_colors=colors, shading="lambert", ambient=0.3).rgb
    torch.testing.assert_close(lit, colors[0].expand(1, 16, 16, 3))
    side = torch.tensor([math.sin(math.radians(60)), 0.0, math.cos(math.radians(60))])
    lit = render(
        verts,
        faces,
        cams,
        vertex_colors=colors,
        shading="lambert",
        ambient=0.3,
        light_direction=side,
    ).rgb
    torch.testing.assert_close(lit, (colors[0] * (0.3 + 0.7 * 0.5)).expand(1, 16, 16, 3))
    # the back of an open mesh is lit like its front (two-sided)
    back = Cameras.orbit(0.0, 180.0, 2.0, 40.0, (16, 16))
    torch.testing.assert_close(
        render(verts, faces, back, vertex_colors=colors, shading="lambert").rgb, lit * 0 + colors[0]
    )
    gray = render(verts, faces, cams).rgb
    torch.testing.assert_close(gray, torch.full((1, 16, 16, 3), 0.7))


def test_textured_quad_shows_the_checker_cells_where_the_uvs_put_them():
    cams = Cameras.orbit(0.0, 0.0, 2.0, 40.0, (32, 32))
    half = 2.0 * math.tan(math.radians(20.0))  # the quad fills the view exactly
    verts = torch.tensor([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0.0]])
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    uvs = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    cells = (torch.arange(4)[:, None] + torch.arange(4)[None, :]) % 2
    tex = cells.float()[..., None].repeat_interleave(8, 0).repeat_interleave(8, 1).expand(32, 32, 3)
    out = render(verts, faces, cams, uvs=uvs, uv_faces=faces, texture=tex, antialias=False)
    # one texel per pixel, texture row 0 in image row 0
    torch.testing.assert_close(out.rgb[0], tex, atol=1e-4, rtol=0)


@pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="needs numba")
def test_threads_give_the_same_images_and_gradients_as_one_thread():
    """Views split over threads: the same images bit for bit, and the same gradients w.r.t.
    tables of one row shared by the views (vertices, colors, texture, light, summed over the
    threads) and of a row per view (frames, background), with silhouette pairs in every
    view's share."""
    from textmesh4d.render.cpu_kernels import view_ranges

    assert view_ranges(5, 2) == [(0, 2), (2, 5)] and view_ranges(3, 8) == [(0, 1), (1, 2), (2, 3)]
    assert view_ranges(4, 1) == [(0, 4)]
    v, f = icosphere(3, 0.7)
    g = torch.Generator().manual_seed(3)
    n = 5
    cams = Cameras.orbit(
        torch.linspace(-20.0, 30.0, n), torch.linspace(0.0, 280.0, n), 2.4, 40.0, (40, 48)
    ).to(dtype=D64)
    frames = torch.stack([v * (0.9 + 0.05 * i) for i in range(n)]).to(D64)
    colors = torch.rand(v.shape[0], 3, generator=g, dtype=D64)
    tex = torch.rand(16, 16, 3, generator=g, dtype=D64)
    uvs = torch.rand(v.shape[0], 2, generator=g, dtype=D64)
    grad = torch.rand(n, 40, 48, 3, generator=g, dtype=D64)
    cases = [
        ("shared", v.to(D64), {"vertex_colors": colors, "shading": "lambert"}),
        ("frames", frames, {"vertex_colors": colors.expand(n, -1, -1), "shading": "albedo"}),
        ("normal", frames, {"shading": "normal"}),
        ("texture", v.to(D64), {"uvs": uvs, "texture": tex, "shading": "lambert"}),
        ("light", v.to(D64), {"shading": "lambert", "light_direction": [0.3, 0.5, 1.0]}),
    ]
    for name, verts, kwargs in cases:
        results = []
        for threads in (1, 2, 3, 8):
            inputs = {"vertices": verts.clone().requires_grad_(True)}
            inputs.update(
                {k: x.clone().requires_grad_(True) for k, x in kwargs.items() if k != "uvs"
                 and isinstance(x, torch.Tensor)}
            )  # fmt: skip
            light = torch.tensor(kwargs.get("light_direction", [0.0, 0.0, 1.0]), dtype=D64)
            light.requires_grad_(True)
            bg = torch.full((n, 40, 48, 3), 0.5, dtype=D64, requires_grad=True)
            call = {**kwargs, **{k: x for k, x in inputs.items() if k != "vertices"}}
            if "light_direction" in kwargs:
                call["light_direction"] = light
            out = render(
                inputs["vertices"], f, cams, background=bg, threads=threads, backend="numba",
                **call,
            )  # fmt: skip
            (out.rgb * grad).sum().backward()
            grads = [x.grad for x in inputs.values()] + [bg.grad]
            if "light_direction" in kwargs:
                grads.append(light.grad)
            results.append((out.rgb.detach(), out.alpha.detach(), grads))
        rgb, alpha, grads = results[0]
        assert (alpha % 1 != 0).sum() > 20 * n, name  # blended silhouettes in the views
        for other_rgb, other_alpha, other_grads in results[1:]:
            assert torch.equal(other_rgb, rgb) and torch.equal(other_alpha, alpha), name
            for a, b in zip(grads, other_grads, strict=True):
                assert a is not None and a.abs().sum() > 0, name
                torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-12, msg=name)
    with pytest.raises(RenderError, match="threads"):
        render(v, f, cams, threads=0)


def test_render_output_fields_and_bad_input():
    v, f = icosphere(1)
    cams = Cameras.orbit(torch.zeros(2), torch.tensor([0.0, 90.0]), 3.0, 40.0, (8, 12))
    out = render(v, f, cams)
    assert isinstance(out, RenderOutput)
    assert out.rgb.shape == (2, 8, 12, 3) and out.alpha.shape == (2, 8, 12, 1)
    assert (
        out.normal.shape == (2, 8, 12, 3)
        and out.depth.shape == (2, 8, 12, 1)
        and out.face_id.shape == (2, 8, 12)
    )
    with pytest.raises(RenderError):
        render(v, f, cams, shading="phong")
    with pytest.raises(RenderError):
        render(torch.stack([v, v, v]), f, cams)
    with pytest.raises(RenderError):
        render(v, f, cams, texture=torch.rand(4, 4, 3))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.skipif(not nvdiffrast_backend.installed(), reason="nvdiffrast is not installed")
def test_nvdiffrast_backend_matches_the_pytorch_backend():
    v, f = icosphere(3, 0.6)
    cams = Cameras.orbit(
        torch.tensor([0.0, 30.0]), torch.tensor([0.0, 60.0]), 2.0, 40.0, (64, 64)
    ).to("cuda")
    colors = torch.rand_like(v)
    v, f, colors = v.cuda(), f.cuda(), colors.cuda()
    fast = render(v, f, cams, vertex_colors=colors)
    from textmesh4d.render import rasterizer

    frags = rasterizer.rasterize(
        cams.transform_points(v), f, (64, 64), near=cams.near, far=cams.far
    )
    agree = (fast.face_id == frags.face_id).float().mean()
    assert agree > 0.995
    ours = render(v.cpu(), f.cpu(), cams.to("cpu"), vertex_colors=colors.cpu())
    assert (fast.rgb.cpu() - ours.rgb).abs().mean() < 0.01


def test_geometry_images_are_made_on_access_in_the_render_calls_autograd_mode():
    v, f = icosphere(2, 0.7)
    cams = Cameras.orbit(torch.tensor([20.0]), torch.tensor([40.0]), 2.4, 45.0, (24, 24))
    verts = v.clone().requires_grad_(True)
    out = render(verts, f, cams, shading="lambert")
    with torch.no_grad():  # accessed later under no_grad: still on the render call's graph
        normal, depth = out.normal, out.depth
    assert normal.requires_grad and depth.requires_grad
    depth.sum().backward()
    assert verts.grad.abs().sum() > 0
    with torch.no_grad():
        quiet = render(v, f, cams)
    assert not quiet.depth.requires_grad
    assert torch.equal(quiet.face_id, out.face_id)
    assert torch.equal(quiet.depth, depth.detach())
