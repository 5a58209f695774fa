"""Rasterizer primitives: coverage, perspective-correct interpolation, clipping, texture, antialias."""

from __future__ import annotations

import importlib.util
import math

import pytest
import torch

from textmesh4d.errors import RenderError
from textmesh4d.geometry.primitives import box, grid
from textmesh4d.render.antialias import antialias
from textmesh4d.render.camera import Cameras
from textmesh4d.render.rasterizer import edge_topology, interpolate, rasterize
from textmesh4d.render.texture_sampling import texture

H, W = 24, 32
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


def clip_from_pixels(xy: torch.Tensor, w: torch.Tensor | float = 1.0) -> torch.Tensor:
    """Clip positions (N,4) that project to pixel coordinates xy (N,2) (x right, y down) at depth w."""
    w = torch.as_tensor(w, dtype=D64).expand(len(xy))
    x = (xy[:, 0] / W * 2 - 1) * w
    y = (1 - xy[:, 1] / H * 2) * w
    return torch.stack([x, y, torch.zeros_like(w), w], -1)


def quad(x0: float, x1: float, y0: float, y1: float) -> tuple[torch.Tensor, torch.Tensor]:
    xy = torch.tensor([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=D64)
    return clip_from_pixels(xy)[None], torch.tensor([[0, 1, 2], [0, 2, 3]])


@pytest.mark.parametrize("backend", BACKENDS)
def test_axis_aligned_quad_covers_exactly_the_pixel_centers_inside(backend):
    pos, faces = quad(3.2, 11.7, 4.0, 9.5)
    frags = rasterize(pos, faces, (H, W), backend=backend)
    mask = frags.mask[0, ..., 0]
    rows = (torch.arange(H) + 0.5)[:, None]
    cols = (torch.arange(W) + 0.5)[None, :]
    expected = ((cols >= 3.2) & (cols <= 11.7) & (rows >= 4.0) & (rows <= 9.5)).to(mask.dtype)
    torch.testing.assert_close(mask, expected)


@pytest.mark.parametrize("backend", BACKENDS)
def test_tessellated_quad_is_watertight(backend):
    v, f = grid(13, 9, width=1.7, height=1.1)  # irregular pixel positions of vertices
    cams = Cameras.look_at(
        torch.tensor([[0.1, 0.05, 2.0]]), (0.1, 0.05, 0.0), fov_deg=50.0, resolution=(H, W)
    )
    pos = cams.transform_points(v)
    tess = rasterize(pos, f, (H, W), backend=backend).mask
    corners = torch.tensor(
        [[-0.85, -0.55, 0.0], [0.85, -0.55, 0.0], [0.85, 0.55, 0.0], [-0.85, 0.55, 0.0]]
    )
    coarse = rasterize(
        cams.transform_points(corners),
        torch.tensor([[0, 1, 2], [0, 2, 3]]),
        (H, W),
        backend=backend,
    ).mask
    torch.testing.assert_close(tess, coarse)


@pytest.mark.parametrize("backend", BACKENDS)
def test_pixel_centers_on_a_shared_edge_are_drawn_once(backend):
    # the diagonal of a square quad runs exactly through the pixel centers of a diagonal
    pos, faces = quad(0.0, float(H), 0.0, float(H))
    frags = rasterize(pos, faces, (H, W), backend=backend)
    assert (frags.face_id[0, :, :H] >= 0).all() and (frags.face_id[0, :, H:] == -1).all()
    # both faces contain the diagonal's centers at the same depth: the lower face index wins
    diagonal = torch.arange(H)
    assert (frags.face_id[0, diagonal, diagonal] == 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_perspective_correct_interpolation_on_a_slanted_quad(backend):
    # a plane through the origin tilted 60° about x, seen from z = 3
    cams = Cameras.orbit(0.0, 0.0, 3.0, 50.0, (H, W)).to(dtype=D64)
    s, c = math.sin(math.radians(60)), math.cos(math.radians(60))
    corners = torch.tensor([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=D64)
    verts = torch.stack([corners[:, 0], corners[:, 1] * c, -corners[:, 1] * s], -1)
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    frags = rasterize(cams.transform_points(verts), faces, (H, W), backend=backend)
    point = interpolate(verts, frags, faces, backend=backend)[0]
    depth = frags.depth[0, ..., 0]
    # analytic: the ray through each pixel center meets the plane n·x = 0, n = (0, s, c)
    rows, cols = torch.meshgrid(
        torch.arange(H, dtype=D64), torch.arange(W, dtype=D64), indexing="ij"
    )
    f = cams.focal[0, 1]
    ray = torch.stack(
        [(cols + 0.5 - W / 2) / f, -(rows + 0.5 - H / 2) / f, -torch.ones_like(rows)], -1
    )
    eye = torch.tensor([0.0, 0.0, 3.0], dtype=D64)
    n = torch.tensor([0.0, s, c], dtype=D64)
    t = -(eye @ n) / (ray @ n)
    hit = eye + t[..., None] * ray
    covered = frags.mask[0, ..., 0] > 0
    assert covered.sum() > 100
    torch.testing.assert_close(point[covered], hit[covered], atol=1e-9, rtol=0)
    # |ray_z| = 1, so t is the view depth
    torch.testing.assert_close(depth[covered], t[covered], atol=1e-9, rtol=0)
    # the covered set is exactly where the analytic hit lies inside the quad
    inside = (hit[..., 0].abs() <= 1) & ((hit[..., 1] / c).abs() <= 1)
    assert torch.equal(covered, inside)


@pytest.mark.parametrize("backend", BACKENDS)
def test_near_plane_clips_per_pixel_and_geometry_behind_the_eye_never_draws(backend):
    # a floor quad reaching from far in front of the camera to behind it
    cams = Cameras.look_at(
        torch.tensor([[0.0, 1.0, 0.0]]), (0.0, 1.0, -1.0), fov_deg=90.0, resolution=(H, W), near=0.5
    )
    cams = cams.to(dtype=D64)
    verts = torch.tensor([[-5, 0, 3], [5, 0, 3], [5, 0, -10], [-5, 0, -10.0]], dtype=D64)
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    frags = rasterize(
        cams.transform_points(verts), faces, (H, W), near=cams.near, far=cams.far, backend=backend
    )
    depth = frags.depth[0, ..., 0]
    rows, cols = torch.meshgrid(
        torch.arange(H, dtype=D64), torch.arange(W, dtype=D64), indexing="ij"
    )
    f = cams.focal[0, 1]
    ray_y = -(rows + 0.5 - H / 2) / f
    t = 1.0 / (-ray_y)  # the ray (x, ray_y, −1)·t meets y = 0 (camera at height 1)
    z_world = -t  # the camera sits at z = 0 looking down −z
    x_world = (cols + 0.5 - W / 2) / f * t
    expected = (ray_y < 0) & (t >= 0.5) & (z_world >= -10) & (x_world.abs() <= 5)
    covered = depth > 0
    assert torch.equal(covered, expected)  # only the lower half, nothing above the horizon
    torch.testing.assert_close(depth[covered], t[covered], atol=1e-9, rtol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_degenerate_and_sub_pixel_faces_are_harmless(backend):
    pos, faces = quad(4.0, 20.0, 3.0, 15.0)
    base = rasterize(pos, faces, (H, W), backend=backend)
    xy = [
        [6.0, 6.0],
        [7.5, 7.5],
        [9.0, 9.0],
        [7.0, 5.0],
        [7.01, 5.0],
        [7.0, 5.01],
        [11.49, 8.49],
        [11.52, 8.49],
        [11.49, 8.52],
    ]
    extra = clip_from_pixels(torch.tensor(xy, dtype=D64), 0.5)  # nearer than the quad
    pos2 = torch.cat([pos[0], extra])[None].clone().requires_grad_(True)
    # repeated vertex, collinear, all three the same, tiny between pixel centers, tiny on one center
    bad = torch.tensor([[4, 4, 6], [4, 5, 6], [5, 5, 5], [7, 8, 9], [10, 11, 12]])
    faces2 = torch.cat([faces, bad])
    frags = rasterize(pos2, faces2, (H, W), backend=backend)
    changed = frags.face_id != base.face_id
    # the tiny face on a pixel center changes that pixel only
    assert changed.sum() == 1 and frags.face_id[0, 8, 11] == 6
    color = interpolate(torch.rand(13, 3, dtype=D64), frags, faces2, backend=backend)
    out = antialias(torch.cat([color, frags.mask], -1), frags, pos2, faces2, backend=backend)
    out.sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(pos2.grad).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_antialias_gives_the_exact_coverage_of_a_vertical_edge(backend):
    for x_edge in (10.2, 10.5, 10.8, 11.3):
        pos, faces = quad(4.0, x_edge, 5.0, 20.0)
        frags = rasterize(pos, faces, (H, W), backend=backend)
        alpha = antialias(frags.mask, frags, pos, faces, backend=backend)[0, ..., 0]
        # every row inside [5, 20] covers x_edge − 4 pixels: the boundary columns fractionally
        torch.testing.assert_close(alpha[5:20].sum(-1), torch.full((15,), x_edge - 4.0, dtype=D64))
        assert alpha[:5].sum() == 0 and alpha[20:].sum() == 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_antialias_gradient_matches_finite_differences(backend):
    pos, faces = quad(4.3, 13.6, 5.2, 17.7)
    pos = pos.clone()
    # move one corner: two slanted edges
    pos[0, 2, :2] = clip_from_pixels(torch.tensor([[15.4, 18.8]], dtype=D64))[0, :2]
    weights = torch.rand(1, H, W, 1, dtype=D64)

    def loss(p):
        frags = rasterize(p, faces, (H, W), backend=backend)
        return (antialias(frags.mask, frags, p, faces, backend=backend) * weights).sum()

    p = pos.clone().requires_grad_(True)
    loss(p).backward()
    eps = 1e-6
    for corner in range(4):
        for axis in range(2):
            dp = torch.zeros_like(pos)
            dp[0, corner, axis] = eps
            fd = (loss(pos + dp) - loss(pos - dp)) / (2 * eps)
            assert float(p.grad[0, corner, axis]) == pytest.approx(float(fd), rel=1e-5, abs=1e-7)


def test_texture_lookup_of_a_checker():
    # 4×4 cells of one texel each
    checker = torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=D64).repeat(2, 2)
    tex = torch.stack([checker, 1 - checker, torch.full_like(checker, 0.25)], -1)  # (4,4,3)
    rows, cols = torch.meshgrid(torch.arange(4), torch.arange(4), indexing="ij")
    # texel (row, col) center: u = (col + ½)/4, v = 1 − (row + ½)/4 (row 0 is the top)
    uv = torch.stack([(cols + 0.5) / 4, 1 - (rows + 0.5) / 4], -1).reshape(-1, 2).to(D64)
    torch.testing.assert_close(texture(tex, uv), tex.reshape(-1, 3))
    # halfway between two texels: their mean; across the u = 1 seam with repeat: texels 3 and 0
    mid = torch.tensor([[0.25, 1 - 0.125], [0.0, 1 - 0.125]], dtype=D64)
    got = texture(tex, mid, wrap="repeat")
    torch.testing.assert_close(got[0], (tex[0, 0] + tex[0, 1]) / 2)
    torch.testing.assert_close(got[1], (tex[0, 3] + tex[0, 0]) / 2)
    torch.testing.assert_close(texture(tex, mid, wrap="clamp")[1], tex[0, 0])


def test_mip_mapping_averages_a_minified_checker():
    checker = (torch.arange(8)[:, None] + torch.arange(8)[None, :]) % 2
    tex = checker.to(D64)[..., None].expand(8, 8, 3)
    uv = torch.rand(50, 2, dtype=D64)
    step = torch.full((50, 2), 0.0, dtype=D64)
    # a footprint of two texels per pixel: mip level 1, where the checker is gray
    step[:, 0] = 2.0 / 8
    dr = torch.zeros_like(step)
    dr[:, 1] = 2.0 / 8
    torch.testing.assert_close(
        texture(tex, uv, uv_dc=step, uv_dr=dr), torch.full((50, 3), 0.5, dtype=D64)
    )
    # a footprint under one texel keeps the full-resolution bilinear lookup
    torch.testing.assert_close(texture(tex, uv, uv_dc=step / 4, uv_dr=dr / 4), texture(tex, uv))


def test_edge_topology_of_a_closed_box():
    _, faces = box(segments=2)
    faces = faces.long()
    opposite = edge_topology(faces)
    assert (opposite >= 0).all()
    ring = [[1, 2], [2, 0], [0, 1]]
    for k in range(3):
        nb = opposite[:, k]
        edge = faces[:, ring[k]].sort(-1).values
        # the neighbor owns the same edge, and points back
        nb_edges = torch.stack([faces[nb][:, r].sort(-1).values for r in ring], 1)
        assert ((nb_edges == edge[:, None]).all(-1)).any(-1).all()
        assert (opposite[nb] == torch.arange(len(faces))[:, None]).any(-1).all()


def test_bad_rasterizer_input_raises_render_error():
    with pytest.raises(RenderError):
        rasterize(torch.zeros(1, 3, 3), torch.tensor([[0, 1, 2]]), (4, 4))
    with pytest.raises(RenderError):
        rasterize(torch.zeros(1, 3, 4), torch.tensor([[0, 1, 3]]), (4, 4))
