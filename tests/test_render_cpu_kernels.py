"""The compiled CPU path (numba) against the PyTorch reference path of the rasterizer."""

from __future__ import annotations

import pytest
import torch

from textmesh4d.errors import RenderError
from textmesh4d.geometry.primitives import grid, icosphere, torus, uv_sphere
from textmesh4d.render.antialias import antialias
from textmesh4d.render.camera import Cameras
from textmesh4d.render.rasterizer import edge_topology, interpolate, rasterize

pytest.importorskip("numba", reason="the compiled CPU path needs numba")


def _scenes():
    """(name, clip positions (B,V,4), faces) of meshes that exercise the coverage rules."""
    sphere_v, sphere_f = uv_sphere(17, 30, radius=0.8)
    ico_v, ico_f = icosphere(3, 0.7)
    torus_v, torus_f = torus(24, 12, 0.6, 0.25)
    grid_v, grid_f = grid(13, 9, width=1.7, height=1.1)
    orbit = Cameras.orbit(
        torch.tensor([-20.0, 10.0, 60.0]), torch.tensor([0.0, 135.0, 250.0]), 2.2, 45.0, (37, 53)
    )
    # a camera inside the torus tube's ring plane, so faces straddle the eye plane and the
    # near plane clips them per pixel
    close = Cameras.look_at(
        torch.tensor([[0.6, 0.0, 0.05]]), (0.0, 0.0, 0.0), fov_deg=100.0, resolution=(31, 40)
    )
    # the grid's vertex rows fall on pixel centers: many centers lie on shared edges
    aligned = Cameras.look_at(
        torch.tensor([[0.0, 0.0, 2.0]]), (0.0, 0.0, 0.0), fov_deg=50.0, resolution=(24, 32)
    )
    # each face twice, wound both ways: every covered pixel is a tie between a face seen from
    # the front and one seen from behind, the lower index first or second
    twins = grid_f[:, [0, 2, 1]]
    # a smaller grid seen from behind in front of one seen from the front: drawn after it,
    # it must still win where it is nearer (and nowhere else)
    near_v = grid_v * torch.tensor([0.6, 0.6, 1.0]) + torch.tensor([0.1, 0.0, 0.4])
    layered_v = torch.cat([grid_v, near_v])
    layered_f = torch.cat([grid_f, twins + grid_v.shape[0]])
    for name, v, f, cams in (
        ("sphere", sphere_v, sphere_f, orbit),
        ("icosphere", ico_v, ico_f, orbit),
        ("torus", torus_v, torus_f, orbit),
        ("torus-close", torus_v, torus_f, close),
        ("grid", grid_v, grid_f, aligned),
        ("grid-twins-back-first", grid_v, torch.cat([twins, grid_f]), aligned),
        ("grid-twins-front-first", grid_v, torch.cat([grid_f, twins]), orbit),
        ("grid-layered", layered_v, layered_f, aligned),
    ):
        for dtype in (torch.float32, torch.float64):
            c = cams.to(dtype=dtype)
            yield f"{name}-{dtype}", c.transform_points(v.to(dtype).expand(len(c), -1, -1)), f, c


@pytest.mark.parametrize("max_block", [16, 5])
def test_numba_face_ids_equal_the_torch_path_bit_for_bit(max_block):
    from textmesh4d.render import render

    # the one-pass render and its backward first: the z-buffer kernels they share must keep
    # their own floating-point flags (numba builds callees with the caller's fastmath)
    for dtype in (torch.float32, torch.float64):
        v, f = icosphere(2, 0.7)
        verts = v.to(dtype).requires_grad_(True)
        cams = Cameras.orbit(torch.tensor([10.0]), torch.tensor([30.0]), 2.4, 45.0, (16, 16))
        render(verts, f, cams.to(dtype=dtype), shading="lambert").rgb.sum().backward()
    for name, pos, faces, cams in _scenes():
        res = cams.resolution
        kw = {"near": cams.near, "far": cams.far, "max_block": max_block}
        ref = rasterize(pos, faces, res, backend="torch", **kw)
        fast = rasterize(pos, faces, res, backend="numba", **kw)
        assert (ref.face_id >= 0).any(), name
        assert torch.equal(fast.face_id, ref.face_id), name
        assert torch.equal(fast.bary, ref.bary) and torch.equal(fast.view_depth, ref.view_depth)


def test_numba_antialias_and_interpolation_equal_the_torch_path_with_gradients():
    g = torch.Generator().manual_seed(3)
    blended = 0
    for name, pos, faces, cams in _scenes():
        if pos.dtype != torch.float64:
            continue
        res = cams.resolution
        colors = torch.rand(pos.shape[1], 3, dtype=pos.dtype, generator=g)
        weights = torch.rand(len(cams), *res, 4, dtype=pos.dtype, generator=g)
        results = {}
        for backend in ("torch", "numba"):
            p = pos.clone().requires_grad_(True)
            c = colors.clone().requires_grad_(True)
            frags = rasterize(p, faces, res, near=cams.near, far=cams.far, backend=backend)
            color = interpolate(c, frags, faces, backend=backend)
            image = antialias(torch.cat([color, frags.mask], -1), frags, p, faces, backend=backend)
            (image * weights).sum().backward()
            results[backend] = (image.detach(), p.grad, c.grad)
        for ref, fast in zip(results["torch"], results["numba"], strict=True):
            torch.testing.assert_close(fast, ref, rtol=1e-9, atol=1e-10, msg=name)
        blended += int((results["torch"][0][..., 3] % 1 != 0).sum())
    assert blended > 100  # silhouettes were blended (the gradients reach their vertices)


def test_silhouette_mask_keeps_every_pair_of_the_full_scan():
    """The pair scan visits only pixels near silhouette edges: the same pairs as a scan of
    every pixel (an all-ones mask), on the test scenes and on a bumpy sphere whose folds make
    silhouettes inside the outline."""
    import numpy as np

    from textmesh4d.render import cpu_kernels
    from textmesh4d.render.rasterizer import homogeneous_pixels

    g = torch.Generator().manual_seed(5)
    v, f = uv_sphere(25, 48, radius=0.8)
    bumpy = v * (1.0 + 0.15 * torch.rand(v.shape[0], 1, generator=g))
    cams = Cameras.orbit(torch.tensor([5.0, 40.0]), torch.tensor([0.0, 200.0]), 2.3, 40.0, (90, 70))
    scenes = list(_scenes()) + [("bumpy", cams.transform_points(bumpy.expand(2, -1, -1)), f, cams)]
    # a triangle with a corner far off screen (x/w = 1e25, as just in front of the eye plane;
    # past the int64 range in pixels): its two long edges cross the image nearly flat
    wedge = torch.tensor(
        [[[-0.5, -0.3, 0.0, 1.0], [-0.4, 0.5, 0.0, 1.0], [1e25, 0.1e25, 0.0, 1e0]]],
        dtype=torch.float64,
    )
    scenes.append(("far-corner", wedge, torch.tensor([[0, 1, 2]]), scenes[1][3][:1]))
    for name, pos, faces, cams in scenes:
        res = cams.resolution
        frags = rasterize(pos, faces, res, near=cams.near, far=cams.far, backend="numba")
        b, (h, w) = pos.shape[0], res
        face_id = frags.face_id.reshape(b, h, w).numpy().astype(np.int64)
        depth = torch.full((b * h * w,), float("inf"), dtype=pos.dtype)
        depth[frags.pixel] = frags.view_depth
        depth = depth.reshape(b, h, w).numpy()
        hv = homogeneous_pixels(pos, res)
        cw = hv[..., 2]
        proj = (hv[..., :2] / torch.where(cw > 0, cw, torch.ones_like(cw))[..., None]).numpy()
        faces_n = faces.numpy()
        topology = cpu_kernels.edge_topology(faces_n, pos.shape[1])
        orient = np.zeros(faces.shape[0], proj.dtype)
        front = np.zeros(faces.shape[0], np.bool_)
        for view in range(b):
            cpu_kernels._face_orientation(proj[view], cw[view].numpy(), faces_n, orient, front)
            found = []
            every = cpu_kernels._pair_mask(h, w)
            for r in range(h):
                cpu_kernels._mark_row_span(every, r, -1.0, w + 1.0, w)
            assert every[:, :w].all()
            for mask in (cpu_kernels._pair_mask(h, w), every):
                pairs, n = cpu_kernels._view_pairs(
                    view, face_id[view], depth[view], proj[view], faces_n, topology, orient, front,
                    32, np.empty((8, 4), np.int64), 0, mask,
                )  # fmt: skip
                found.append(pairs[:n])
                assert not mask.any(), name  # left clear for the next view
            assert len(found[1]) > 0 or name.startswith("grid"), name
            np.testing.assert_array_equal(found[0], found[1], err_msg=name)


def test_backend_selection_errors_are_render_errors():
    pos, faces = next(iter(_scenes()))[1:3]
    with pytest.raises(RenderError, match="unknown backend"):
        rasterize(pos, faces, (8, 8), backend="gpu")
    with pytest.raises(RenderError, match="float32/float64 CPU"):
        rasterize(pos.half(), faces, (8, 8), backend="numba")


def test_numba_edge_topology_equals_the_torch_path():
    from textmesh4d.render import cpu_kernels

    meshes = [uv_sphere(17, 30), icosphere(2), torus(24, 12), grid(5, 4)]
    # non-manifold: four faces on the edge (0, 1), two of them wound against the others
    meshes.append((None, torch.tensor([[0, 1, 2], [1, 0, 3], [0, 1, 4], [1, 0, 5], [2, 1, 0]])))
    for _, faces in meshes:
        fast = cpu_kernels.edge_topology(faces.numpy(), int(faces.max()) + 1)
        assert torch.equal(torch.from_numpy(fast), edge_topology(faces))


def test_render_with_numba_equals_render_with_torch_including_gradients():
    from textmesh4d.render import render

    v, f = icosphere(3, 0.7)
    cams = Cameras.orbit(
        torch.tensor([0.0, 40.0]), torch.tensor([30.0, 200.0]), 2.4, 45.0, (29, 35)
    ).to(dtype=torch.float64)
    g = torch.Generator().manual_seed(5)
    colors = torch.rand(v.shape[0], 3, dtype=torch.float64, generator=g)
    background = torch.rand(2, 29, 35, 3, dtype=torch.float64, generator=g)
    weights = torch.rand(2, 29, 35, 3, dtype=torch.float64, generator=g)
    results = {}
    for backend in ("torch", "numba"):
        verts = v.double().clone().requires_grad_(True)
        col = colors.clone().requires_grad_(True)
        bg = background.clone().requires_grad_(True)
        out = render(
            verts, f, cams, vertex_colors=col, background=bg, shading="lambert", backend=backend
        )
        ((out.rgb * weights).sum() + out.alpha.sum()).backward()
        results[backend] = (
            out.rgb,
            out.alpha,
            out.depth,
            out.normal,
            verts.grad,
            col.grad,
            bg.grad,
        )
    for ref, fast in zip(results["torch"], results["numba"], strict=True):
        torch.testing.assert_close(fast.detach(), ref.detach(), rtol=1e-9, atol=1e-10)


def _render_both(make_inputs, **kwargs):
    """{backend: (images…, gradients…)} of render on both paths (float64, random image weights)."""
    from textmesh4d.render import render

    results = {}
    for backend in ("torch", "numba"):
        inputs = make_inputs()
        out = render(**{**kwargs, **inputs}, backend=backend)
        g = torch.Generator().manual_seed(11)
        loss = sum(
            (image * torch.rand(image.shape, dtype=image.dtype, generator=g)).sum()
            for image in (out.rgb, out.alpha, out.normal, out.depth)
        )
        leaves = [t for t in inputs.values() if isinstance(t, torch.Tensor) and t.requires_grad]
        grads = torch.autograd.grad(loss, leaves, allow_unused=True)  # normal shading: no albedo
        grads = [
            torch.zeros_like(t) if d is None else d for t, d in zip(leaves, grads, strict=True)
        ]
        results[backend] = (out.rgb, out.alpha, out.normal, out.depth, *grads)
    return results


@pytest.mark.parametrize("shading", ["albedo", "lambert", "normal"])
@pytest.mark.parametrize("albedo", ["gray", "vertex", "texture"])
def test_fused_shading_equals_the_torch_path_with_gradients(shading, albedo):
    """The compiled Shade and GeometryImage kernels against the PyTorch facade: per-view
    vertices (a 4D mesh), per-view colors or a texture, a light direction with gradient."""
    v, f = uv_sphere(9, 16, radius=0.7)
    cams = Cameras.orbit(
        torch.tensor([10.0, -30.0]), torch.tensor([20.0, 160.0]), 2.3, 45.0, (23, 27)
    ).to(dtype=torch.float64)
    g = torch.Generator().manual_seed(7)
    wobble = 0.05 * torch.randn(2, *v.shape, dtype=torch.float64, generator=g)
    colors = torch.rand(2, v.shape[0], 3, dtype=torch.float64, generator=g)
    uvs = torch.rand(v.shape[0], 2, dtype=torch.float64, generator=g)
    tex = torch.rand(16, 16, 3, dtype=torch.float64, generator=g)
    light = torch.tensor([[0.3, 1.0, 0.5], [-1.0, 0.2, 0.4]], dtype=torch.float64)

    def make_inputs():
        inputs = {"vertices": (v.double() + wobble).requires_grad_(True)}
        if shading == "lambert":
            inputs["light_direction"] = light.clone().requires_grad_(True)
        if albedo == "vertex":
            inputs["vertex_colors"] = colors.clone().requires_grad_(True)
        elif albedo == "texture":
            inputs["uvs"] = uvs
            inputs["texture"] = tex.clone().requires_grad_(True)
        return inputs

    results = _render_both(make_inputs, faces=f, cameras=cams, shading=shading, ambient=0.25)
    assert (results["torch"][1] > 0).any()
    for ref, fast in zip(results["torch"], results["numba"], strict=True):
        torch.testing.assert_close(fast.detach(), ref.detach(), rtol=1e-9, atol=1e-10)
    if shading == "lambert":  # the light's gradient arrives and is not trivially zero
        assert results["torch"][5].abs().max() > 1e-6


def test_compiled_vertex_normals_equal_the_torch_reference_with_gradients():
    from textmesh4d.render import cpu_kernels
    from textmesh4d.render.shading import vertex_normals

    v, f = torus(12, 8, 0.6, 0.25)
    g = torch.Generator().manual_seed(2)
    # two views of a wobbled torus, plus a vertex no face uses (a zero normal)
    verts = v.double() + 0.03 * torch.randn(2, *v.shape, dtype=torch.float64, generator=g)
    verts = torch.cat([verts, torch.ones(2, 1, 3, dtype=torch.float64)], 1)
    weights = torch.randn(verts.shape, dtype=torch.float64, generator=g)
    results = []
    for fn in (vertex_normals, cpu_kernels.VertexNormals.apply):
        x = verts.clone().requires_grad_(True)
        n = fn(x, f)
        (n * weights).sum().backward()
        results.append((n.detach(), x.grad))
    torch.testing.assert_close(results[1], results[0], rtol=1e-9, atol=1e-12)
    assert torch.equal(results[1][0][:, -1], torch.zeros(2, 3, dtype=torch.float64))


@pytest.mark.parametrize("per_view", [False, True])
def test_compiled_pixel_coordinates_equal_the_clip_space_path_with_gradients(per_view):
    """hv straight from the vertices and the cameras' (B,4,3) pixel transform against
    homogeneous_pixels of the clip-space positions, with the gradients w.r.t. the vertices
    (one mesh for all views, or one per view) and the cameras (pose, focal, principal)."""
    import dataclasses

    from textmesh4d.render import cpu_kernels
    from textmesh4d.render.rasterizer import homogeneous_pixels, pixel_transform

    v, _ = icosphere(2, 0.7)
    g = torch.Generator().manual_seed(4)
    cams = Cameras.orbit(
        torch.tensor([-10.0, 30.0, 70.0]), torch.tensor([5.0, 140.0, 260.0]), 2.3, 50.0, (30, 41)
    ).to(dtype=torch.float64)
    verts = v.double() + 0.05 * torch.randn(v.shape, dtype=torch.float64, generator=g)
    if per_view:
        verts = verts + 0.05 * torch.randn(3, *v.shape, dtype=torch.float64, generator=g)
    weights = torch.randn(3, v.shape[0], 3, dtype=torch.float64, generator=g)
    results = []
    for name in ("clip", "compiled"):
        x = verts.clone().requires_grad_(True)
        fields = {
            k: getattr(cams, k).clone().requires_grad_(True) for k in ("c2w", "focal", "principal")
        }
        c = dataclasses.replace(cams, **fields)
        if name == "clip":
            hv = homogeneous_pixels(c.transform_points(x.expand(3, -1, -1)), c.resolution)
        else:
            hv = cpu_kernels.PixelCoordinates.apply(x if per_view else x[None], pixel_transform(c))
        (hv * weights).sum().backward()
        results.append((hv.detach(), x.grad, *(t.grad for t in fields.values())))
    for ref, got in zip(*results, strict=True):
        torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-9)
    assert all(t.abs().sum() > 0 for t in results[1][1:])  # every input gets a gradient


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_backface_culling_keeps_closed_meshes_and_drops_faces_seen_from_behind(backend):
    from textmesh4d.render import render

    for v, f in (uv_sphere(17, 30, radius=0.8), icosphere(2, 0.7)):
        cams = Cameras.orbit(
            torch.tensor([10.0, -40.0, 80.0]),
            torch.tensor([0.0, 120.0, 250.0]),
            2.5,
            40.0,
            (31, 37),
        )
        both = render(v, f, cams, backend=backend)
        culled = render(v, f, cams, backend=backend, cull_backfaces=True)
        assert (both.face_id >= 0).any()
        assert torch.equal(culled.face_id, both.face_id)  # a closed mesh seen from outside
        torch.testing.assert_close(culled.rgb, both.rgb)
    # one triangle, counter-clockwise toward the camera, then wound the other way
    tri = torch.tensor([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.0, 0.5, 0.0]])
    cam = Cameras.look_at(torch.tensor([[0.0, 0.0, 2.0]]), (0.0, 0.0, 0.0), fov_deg=50.0)
    front, back = torch.tensor([[0, 1, 2]]), torch.tensor([[0, 2, 1]])
    seen = render(tri, front, cam, backend=backend, cull_backfaces=True).alpha.sum()
    assert seen > 100
    assert render(tri, back, cam, backend=backend, cull_backfaces=True).alpha.sum() == 0
    assert render(tri, back, cam, backend=backend).alpha.sum() == seen


def test_culled_face_ids_equal_the_torch_path_bit_for_bit():
    for name, pos, faces, cams in _scenes():
        res = cams.resolution
        kw = {"near": cams.near, "far": cams.far, "cull_backfaces": True}
        ref = rasterize(pos, faces, res, backend="torch", **kw)
        fast = rasterize(pos, faces, res, backend="numba", **kw)
        assert torch.equal(fast.face_id, ref.face_id), name


@pytest.mark.parametrize("antialias", [False, True])
def test_one_pass_render_equals_the_torch_path_without_antialiasing_and_culled(antialias):
    """The one-pass compiled render (vertex colors, per-view meshes) with antialiasing off and
    on, back faces culled, against the PyTorch path: images, alpha and gradients."""
    v, f = torus(20, 10, 0.6, 0.25)
    cams = Cameras.orbit(
        torch.tensor([35.0, -20.0, 70.0]), torch.tensor([10.0, 150.0, 300.0]), 2.2, 45.0, (27, 33)
    ).to(dtype=torch.float64)
    g = torch.Generator().manual_seed(9)
    wobble = 0.03 * torch.randn(3, *v.shape, dtype=torch.float64, generator=g)
    colors = torch.rand(v.shape[0], 3, dtype=torch.float64, generator=g)

    def make_inputs():
        return {
            "vertices": (v.double() + wobble).requires_grad_(True),
            "vertex_colors": colors.clone().requires_grad_(True),
        }

    results = _render_both(
        make_inputs,
        faces=f,
        cameras=cams,
        shading="lambert",
        antialias=antialias,
        cull_backfaces=True,
    )
    for ref, fast in zip(results["torch"], results["numba"], strict=True):
        torch.testing.assert_close(fast.detach(), ref.detach(), rtol=1e-9, atol=1e-10)
    fractional = ((results["numba"][1] % 1) != 0).sum()
    assert (fractional > 0) == antialias


@pytest.mark.parametrize("with_colors", [True, False])
def test_one_pass_backward_of_faces_spanning_many_rows_equals_the_torch_path(with_colors):
    """Large faces (an icosahedron refined once, 80 faces over 64² pixels: each face shows in
    runs on many rows, whose sums the backward gathers per face before it scatters to the
    corners) with vertex colors or the constant gray, against the PyTorch path."""
    v, f = icosphere(1, 0.8)
    cams = Cameras.orbit(
        torch.tensor([20.0, -35.0]), torch.tensor([15.0, 230.0]), 2.3, 45.0, (64, 60)
    ).to(dtype=torch.float64)
    g = torch.Generator().manual_seed(12)
    colors = torch.rand(v.shape[0], 3, dtype=torch.float64, generator=g)

    def make_inputs():
        inputs = {"vertices": v.double().clone().requires_grad_(True)}
        if with_colors:
            inputs["vertex_colors"] = colors.clone().requires_grad_(True)
        return inputs

    results = _render_both(make_inputs, faces=f, cameras=cams, shading="lambert")
    for ref, fast in zip(results["torch"], results["numba"], strict=True):
        torch.testing.assert_close(fast.detach(), ref.detach(), rtol=1e-9, atol=1e-10)
    from textmesh4d.render import render

    face_id = render(v, f, cams.to(dtype=torch.float32)).face_id
    rows_per_face = [int((face_id[0] == k).any(dim=1).sum()) for k in face_id[0].unique() if k >= 0]
    assert max(rows_per_face) >= 10  # the faces do span many rows


def test_one_pass_render_with_more_silhouette_pairs_than_its_first_room_equals_the_torch_path(
    monkeypatch,
):
    """A field of 24×24 separate small triangles (each with an outline of its own, some
    tilted toward the camera) gives more silhouette pairs than the forward makes room for at
    first (2·(H + W) per view, and 1024), so the pair arrays grow while views are rendered:
    images and gradients against the PyTorch path, with several threads too."""
    from textmesh4d.render import cpu_kernels
    from textmesh4d.render.cpu import functions as cpu_functions

    n, res = 24, (64, 64)
    g = torch.Generator().manual_seed(21)
    ij = torch.stack(torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij"), -1)
    centers = (ij.reshape(-1, 2).double() + 0.5) / n * 1.8 - 0.9
    corners = 2.2 * torch.tensor([[-0.3, -0.3, 0.0], [0.35, -0.25, 0.0], [-0.2, 0.3, 0.0]]) / n
    tilt = 0.5 * torch.rand(n * n, 1, 1, dtype=torch.float64, generator=g)
    v = torch.cat([centers, torch.zeros(n * n, 1, dtype=torch.float64)], -1)[:, None] + corners
    v[:, :, 2] = v[:, :, 2] + tilt[:, :, 0] * v[:, :, 0]
    v = v.reshape(-1, 3)
    f = torch.arange(3 * n * n).reshape(-1, 3)
    cams = Cameras.orbit(torch.tensor([0.0, 25.0]), torch.tensor([0.0, 30.0]), 2.4, 45.0, res).to(
        dtype=torch.float64
    )
    colors = torch.rand(v.shape[0], 3, dtype=torch.float64, generator=g)
    found = []
    forward = cpu_kernels._render_forward

    def counting(*args):
        out = forward(*args)
        found.append((args[-1] - args[-2], out[2]))  # views of the range, pairs found
        return out

    # RenderPass (render/cpu/functions.py) looks the kernel up in its own module
    monkeypatch.setattr(cpu_functions, "_render_forward", counting)

    def make_inputs():
        return {
            "vertices": v.clone().requires_grad_(True),
            "vertex_colors": colors.clone().requires_grad_(True),
        }

    for threads in (1, 2):
        results = _render_both(
            make_inputs, faces=f, cameras=cams, shading="lambert", threads=threads
        )
        for ref, fast in zip(results["torch"], results["numba"], strict=True):
            torch.testing.assert_close(fast.detach(), ref.detach(), rtol=1e-9, atol=1e-10)
    first_room = [views * 2 * (res[0] + res[1]) + 1024 for views, _ in found]
    assert all(m > room for (_, m), room in zip(found, first_room, strict=True)), found


def _textured_parity(v, f, cams, uvs, tex, *, uv_grad=False, shading="lambert"):
    """Render a textured mesh on both paths (float64) and check that images and gradients
    w.r.t. vertices, texture (and uvs when uv_grad) agree, and that the texture gets a
    gradient; the results of :func:`_render_both`."""

    def make_inputs():
        return {
            "vertices": v.double().clone().requires_grad_(True),
            "uvs": uvs.clone().requires_grad_(uv_grad),
            "texture": tex.clone().requires_grad_(True),
        }

    results = _render_both(make_inputs, faces=f, cameras=cams, shading=shading)
    for ref, fast in zip(results["torch"], results["numba"], strict=True):
        torch.testing.assert_close(fast.detach(), ref.detach(), rtol=1e-9, atol=1e-10)
    assert results["torch"][-1].abs().sum() > 0  # the texture's gradient arrives
    return results


def _footprints(v, f, cams, uvs, tex_wh):
    """Each fragment's screen footprint in level-0 texels of a tex_wh = (W, H) texture: the
    larger of the uv steps per pixel right and down (what the mip choice takes the log2 of)."""
    from textmesh4d.render.rasterizer import interpolate_fragments

    pos = cams.transform_points(v.double().expand(len(cams), -1, -1))
    frags = rasterize(pos, f, cams.resolution, derivatives=True)
    _, uv_dc, uv_dr = interpolate_fragments(uvs, frags, f, derivatives=True)
    scale = torch.tensor(tex_wh, dtype=torch.float64)
    return torch.maximum((uv_dc * scale).norm(dim=-1), (uv_dr * scale).norm(dim=-1))


def test_one_pass_render_of_a_minified_texture_equals_the_torch_path():
    """A texture seen smaller than its texels (trilinear between mip levels, fractional level
    weights) through the one-pass kernel, and with uvs that want a gradient (the fragment
    path), against the PyTorch path: images and gradients w.r.t. vertices and texture."""
    v, f = uv_sphere(13, 24, radius=0.7)
    cams = Cameras.orbit(
        torch.tensor([15.0, -25.0]), torch.tensor([40.0, 210.0]), 2.4, 45.0, (19, 21)
    ).to(dtype=torch.float64)
    g = torch.Generator().manual_seed(4)
    uvs = torch.rand(v.shape[0], 2, dtype=torch.float64, generator=g) * 3.0  # wraps (repeat)
    tex = torch.rand(2, 64, 48, 3, dtype=torch.float64, generator=g)  # one texture per view

    for uv_grad in (False, True):
        _textured_parity(v, f, cams, uvs, tex, uv_grad=uv_grad)
    # the footprints span several texels: the lookups blend two mip levels
    lod = torch.log2(_footprints(v, f, cams, uvs, (48.0, 64.0)))
    assert ((lod > 1.2) & (lod % 1 > 0.1) & (lod % 1 < 0.9)).float().mean() > 0.5


def test_one_pass_render_of_a_single_texel_texture_equals_the_torch_path():
    """A 1×1 texture has a single mip level (the mip choice's other branch). Images and
    gradients w.r.t. vertices and the texel equal the PyTorch path's (uvs in [-0.5, 1.5]:
    every coordinate wraps onto the one texel), and every fully covered pixel shows the
    texel (unlit albedo)."""
    v, f = uv_sphere(9, 16, radius=0.7)
    cams = Cameras.orbit(
        torch.tensor([15.0, -25.0]), torch.tensor([40.0, 210.0]), 2.4, 45.0, (17, 19)
    ).to(dtype=torch.float64)
    g = torch.Generator().manual_seed(5)
    uvs = torch.rand(v.shape[0], 2, dtype=torch.float64, generator=g) * 2.0 - 0.5
    tex = torch.rand(1, 1, 3, dtype=torch.float64, generator=g)
    results = _textured_parity(v, f, cams, uvs, tex, shading="albedo")
    # unlit albedo of a single texel: every covered pixel shows it
    rgb, alpha = results["numba"][0], results["numba"][1]
    inside = (alpha[..., 0] == 1).unsqueeze(-1).expand_as(rgb)
    assert inside.any()
    torch.testing.assert_close(
        rgb[inside].reshape(-1, 3), tex.reshape(1, 3).expand(int(inside[..., 0].sum()), 3)
    )


def test_one_pass_render_of_a_magnified_texture_equals_the_torch_path():
    """A texture seen larger than its texels (several mip levels, but the level weight is 0:
    the one-pass kernels then make one lookup instead of two) against the PyTorch path:
    images and gradients w.r.t. vertices and texture."""
    v, f = uv_sphere(13, 24, radius=0.7)
    cams = Cameras.orbit(
        torch.tensor([15.0, -25.0]), torch.tensor([40.0, 210.0]), 2.4, 45.0, (48, 44)
    ).to(dtype=torch.float64)
    uvs = (v[:, :2].double() * 0.5 + 0.5).clamp(0.0, 1.0)  # smooth: about 8 texels across
    tex = torch.rand(1, 8, 8, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    _textured_parity(v, f, cams, uvs, tex)
    # most footprints are under a texel: level 0 alone
    footprint = _footprints(v, f, cams, uvs, (8.0, 8.0))
    assert (footprint < 1.0).float().mean() > 0.8


def test_prefetch_hint_compiles_for_the_kernels_arrays_and_changes_nothing():
    """The backward's prefetch hint (an LLVM intrinsic) on 1-D, 2-D and 3-D arrays of the
    kernels' dtypes, at the first, a middle and the last row: the sums read afterwards are
    those of NumPy, and the arrays are untouched."""
    np = pytest.importorskip("numpy")
    numba = pytest.importorskip("numba")
    from textmesh4d.render import cpu_kernels

    @numba.njit
    def prefetch_then_sum(a, rows):
        for r in rows:
            cpu_kernels._prefetch(a, r)
        return a.sum()

    rng = np.random.default_rng(0)
    rows = np.array([0, 3, 9], dtype=np.int64)
    for a in (
        rng.random(10, dtype=np.float32),
        rng.random((10, 3)),
        rng.integers(-5, 5, (10, 4, 3)).astype(np.int32),
    ):
        before = a.copy()
        assert prefetch_then_sum(a, rows) == pytest.approx(float(a.sum()))
        np.testing.assert_array_equal(a, before)
