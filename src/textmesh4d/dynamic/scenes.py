"""Built-in 4D scenes: a canonical textured mesh with known ground-truth motion.

Each scene is one connected triangle mesh (parts are welded along a shared line, so
the Poisson solve sees one piece) with face-varying UVs into a procedural texture, and
L ground-truth frames (L,V,3) looping with phase ``t = i / L``:

- ``flag`` (cloth): a striped, checkered flag on a rigid pole. A wave travels along the
  flag away from the pole and grows with the distance from it; the pole stays put.
- ``tube`` (soft body): a ringed, striped tube standing on its base, bending to one side
  and back (a circular bend that keeps lengths along its axis).
- ``flapping`` (articulated): a box body with two flat wings hinged along its sides;
  each wing turns rigidly about its hinge, the whole body bobs up and down.

Scenes fit in a box of side about 1.1 centered at the origin (+Y up), so orbit cameras
at distance ≈ 2.2 with a 40° field of view see all of it. ``Scene.cameras`` gives the
fixed ring of reference views; ``Scene.*_range`` the ranges to sample training views from.

:func:`scene_from_mesh` turns any mesh and a procedural motion (:mod:`.motions`) into a
scene of the same kind, for benchmarks on user meshes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
import torch
from torch import Tensor

from textmesh4d.dynamic.motions import apply_motion, loop_phases, rotate_about_line
from textmesh4d.errors import ConfigError
from textmesh4d.geometry import primitives
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.render.camera import Cameras

SceneName = Literal["flag", "tube", "flapping"]
"""The built-in scenes."""
SCENES: tuple[str, ...] = get_args(SceneName)
"""Names of the built-in scenes."""

_TEXTURE_SIZE = 256


@dataclass
class Scene:
    """A canonical textured mesh, its ground-truth frames and the views to watch it from."""

    name: str
    """Scene name (``flag``, ``tube``, ``flapping``, or ``mesh:<motion>``)."""
    mesh: Mesh
    """The canonical (rest) mesh: vertices (V,3), faces (F,3), UVs, texture (H,W,3)."""
    gt_frames: Tensor
    """(L,V,3) float32 ground-truth positions of every frame."""
    description: str
    """One line saying what moves and how (usable as a text prompt)."""
    view_elevations: tuple[float, ...] = (15.0,) * 8
    """Elevation (degrees) of each fixed reference view."""
    view_azimuths: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0)
    """Azimuth (degrees) of each fixed reference view."""
    distance: float = 2.2
    """Orbit distance of the reference views."""
    fov_deg: float = 40.0
    """Vertical field of view of every view, degrees."""
    elevation_range: tuple[float, float] = (0.0, 30.0)
    """Elevation range (degrees) for randomly sampled views."""
    azimuth_range: tuple[float, float] = (-180.0, 180.0)
    """Azimuth range (degrees) for randomly sampled views."""
    distance_range: tuple[float, float] = (2.1, 2.3)
    """Distance range for randomly sampled views."""

    @property
    def num_frames(self) -> int:
        return int(self.gt_frames.shape[0])

    def cameras(self, resolution: int | tuple[int, int] = 64) -> Cameras:
        """The fixed reference views (N cameras) at ``resolution`` (pixels, square if an int)."""
        res = (resolution, resolution) if isinstance(resolution, int) else tuple(resolution)
        return Cameras.orbit(
            torch.tensor(self.view_elevations),
            torch.tensor(self.view_azimuths),
            self.distance,
            self.fov_deg,
            res,
        )


def load_scene(name: str, num_frames: int = 12) -> Scene:
    """The built-in scene ``name`` (see :data:`SCENES`) with ``num_frames`` ground-truth frames."""
    if num_frames < 1:
        raise ConfigError(f"num_frames must be >= 1, got {num_frames}")
    builders = {"flag": _flag, "tube": _tube, "flapping": _flapping}
    if name not in builders:
        raise ConfigError(f"unknown scene {name!r} (known: {', '.join(SCENES)})")
    return builders[name](num_frames)


def scene_from_mesh(
    mesh: Mesh, motion: str, num_frames: int = 12, amplitude: float | None = None
) -> Scene:
    """A scene animating ``mesh`` with procedural ``motion`` (bend, twist, wave, hop).

    The mesh is centered and scaled to a longest side of 1 (its normalization is recorded);
    a mesh without texture or vertex colors gets a checker texture through box-projected UVs
    so that motion is visible in renders. ``amplitude`` defaults per motion (bend and twist
    1 rad, wave 0.08, hop 0.15).
    """
    from textmesh4d.geometry.mesh import Normalization

    v = mesh.vertices.to(torch.float32)
    lo, hi = v.min(0).values, v.max(0).values
    scale = 1.0 / float((hi - lo).max().clamp_min(1e-12))
    norm = Normalization(offset=(lo + hi) / 2, scale=scale)
    rest = norm.apply(v)
    if mesh.texture is None and mesh.vertex_colors is None:
        uvs, uv_faces = _box_uvs(rest, mesh.faces)
        texture = _texture(lambda s, t: _checker(s, t, 8, 8, (0.9, 0.55, 0.15), (0.15, 0.35, 0.75)))
        canon = Mesh(rest, mesh.faces, uvs, uv_faces, texture, None, norm)
    else:
        canon = Mesh(
            rest, mesh.faces, mesh.uvs, mesh.uv_faces, mesh.texture, mesh.vertex_colors, norm
        )
    defaults = {"bend": 1.0, "twist": 1.0, "wave": 0.08, "hop": 0.15}
    amp = defaults.get(motion, 0.5) if amplitude is None else amplitude
    frames = apply_motion(rest, motion, num_frames, amp)
    return Scene(
        f"mesh:{motion}",
        canon,
        frames,
        f"the object {motion}s",
        distance=2.0,
        distance_range=(1.9, 2.1),
    )


# ----------------------------------------------------------------------------- scenes


def _flag(num_frames: int) -> Scene:
    r, n_around = 0.025, 8  # n_around divisible by 4: a vertex column faces +X exactly
    nx, ny, width, height = 28, 14, 0.85, 0.5
    rows_below = 8  # pole rows below the flag, same spacing as the flag's rows
    dy = height / ny
    pole_len = dy * (ny + rows_below)
    pv, pf = primitives.tube(
        n_around=n_around, n_along=ny + rows_below, radius=r, length=pole_len, capped=True
    )
    pole_uv, pole_uvf = _cylinder_uvs(pv, pf, (0.0, 0.0, 0.2, 1.0))

    # the pole's vertex column at azimuth 90° (x = r, z = 0), rows along +Y
    column = n_around // 4
    root_idx = torch.arange(rows_below, ny + rows_below + 1) * n_around + column
    fv, ff, fuv, _ = primitives.grid_uv(nx, ny, width, height)
    fv = fv + torch.tensor(
        [width / 2 + float(pv[root_idx[0], 0]), float(pv[root_idx[0], 1]) + height / 2, 0.0]
    )
    flag_uv = _to_region(fuv, (0.25, 0.0, 1.0, 1.0))
    # the flag's first column is the pole's line: weld it onto those pole vertices
    grid_idx = torch.arange((nx + 1) * (ny + 1)).reshape(ny + 1, nx + 1)
    fv[grid_idx[:, 0]] = pv[root_idx]
    vertices, faces, uvs, uv_faces, is_second = _weld(
        pv, pf, pole_uv, pole_uvf, fv, ff, flag_uv, ff, grid_idx[:, 0], root_idx
    )

    texture = _texture_atlas(
        [
            (
                (0.0, 0.0, 0.2, 1.0),
                lambda s, t: _rings(s, t, 12, (0.55, 0.45, 0.35), (0.35, 0.28, 0.2)),
            ),
            ((0.25, 0.0, 1.0, 1.0), _flag_pattern),
        ]
    )
    center = (vertices.min(0).values + vertices.max(0).values) / 2
    vertices = vertices - center
    # the cloth waves along X away from the pole; pole vertices (weight 0) stay rigid
    frames = apply_motion(
        vertices,
        "wave",
        num_frames,
        amplitude=0.15,
        axis=0,
        direction=2,
        anchor="min",
        cycles=1.0,
        weights=is_second.float(),
    )
    mesh = Mesh(vertices, faces, uvs, uv_faces, texture)
    return Scene(
        "flag",
        mesh,
        frames,
        "a flag waving in the wind on a rigid pole",
        distance=1.8,
        distance_range=(1.7, 1.9),
    )


def _tube(num_frames: int) -> Scene:
    v, f = primitives.tube(n_around=20, n_along=24, radius=0.16, length=1.0, capped=True)
    uvs, uv_faces = _cylinder_uvs(v, f, (0.0, 0.0, 1.0, 1.0))
    texture = _texture(
        lambda s, t: (
            _checker(s, t, 8, 10, (0.2, 0.65, 0.35), (0.95, 0.9, 0.7))
            * _bands(t, 10, 0.85)[..., None]
        )
    )
    # bend about a line through the base (anchor min Y), toward +X: the top turns 1.1 rad
    frames = apply_motion(v, "bend", num_frames, amplitude=1.1, axis=1, direction=0, anchor="min")
    return Scene(
        "tube",
        Mesh(v, f, uvs, uv_faces, texture),
        frames,
        "a soft green tube bending to one side and back",
        view_elevations=(10.0,) * 8,
    )


def _flapping(num_frames: int) -> Scene:
    body_size = (0.18, 0.12, 0.5)
    bv, bf = primitives.box(body_size, segments=8)
    buv, buvf = _box_uvs(bv, bf, (0.0, 0.0, 0.3, 1.0))
    vertices, faces, uvs, uv_faces = bv, bf, buv, buvf
    span, n_span = 0.42, 10
    wings = []
    for side, region in ((1.0, (0.35, 0.0, 0.65, 1.0)), (-1.0, (0.7, 0.0, 1.0, 1.0))):
        # the hinge: the body's vertex line on its side face at y = 0, ordered along +Z
        hinge_mask = (torch.isclose(bv[:, 0], torch.tensor(side * body_size[0] / 2))) & (
            bv[:, 1].abs() < 1e-7
        )
        hinge_idx = torch.nonzero(hinge_mask).squeeze(1)
        hinge_idx = hinge_idx[torch.argsort(bv[hinge_idx, 2])]
        wv, wf, wuv, grid_idx = _wing(bv[hinge_idx], side, span, n_span)
        wuv = _to_region(wuv, region)
        start = vertices.shape[0]
        vertices, faces, uvs, uv_faces, _ = _weld(
            vertices, faces, uvs, uv_faces, wv, wf, wuv, wf, grid_idx[:, 0], hinge_idx
        )
        wings.append((side, start, vertices.shape[0]))
    texture = _texture_atlas(
        [
            (
                (0.0, 0.0, 0.3, 1.0),
                lambda s, t: _checker(s, t, 3, 8, (0.35, 0.3, 0.55), (0.85, 0.8, 0.3)),
            ),
            ((0.35, 0.0, 0.65, 1.0), _wing_pattern),
            ((0.7, 0.0, 1.0, 1.0), _wing_pattern),
        ]
    )
    t = loop_phases(num_frames)
    angle = 0.75 * torch.sin(2 * math.pi * t)  # wing beat, radians (up and down)
    frames = vertices.to(torch.float64).expand(num_frames, -1, -1).clone()
    z_axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    index = torch.arange(vertices.shape[0])
    for side, start, end in wings:
        is_wing = (index >= start) & (index < end)
        hinge_point = torch.tensor([side * body_size[0] / 2, 0.0, 0.0], dtype=torch.float64)
        moved = rotate_about_line(vertices[is_wing].double(), hinge_point, z_axis, side * angle)
        frames[:, is_wing] = moved
    # the body bobs opposite the wings (down on the upstroke)
    frames[..., 1] -= 0.04 * torch.sin(2 * math.pi * t)[:, None]
    return Scene(
        "flapping",
        Mesh(vertices, faces, uvs, uv_faces, texture),
        frames.to(torch.float32),
        "a bird-like body flapping its two wings",
        view_elevations=(25.0,) * 8,
        elevation_range=(10.0, 45.0),
    )


def _wing(
    hinge: Tensor, side: float, span: float, n_span: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """A flat wing (y = 0) from the hinge points (n,3) outward along ±X, tapering toward its tip.

    Returns vertices, faces (normals +Y), UVs (one per vertex) and the (n, n_span+1) grid indices.
    """
    n = hinge.shape[0]
    xs = torch.linspace(0.0, 1.0, n_span + 1)
    z_mid = hinge[:, 2].mean()
    # taper: the chord shrinks to 45 % at the tip, swept back slightly
    chord_scale = 1.0 - 0.55 * xs
    grid = torch.zeros(n, n_span + 1, 3)
    grid[..., 0] = hinge[:, None, 0] + side * span * xs[None, :]
    grid[..., 2] = z_mid + (hinge[:, None, 2] - z_mid) * chord_scale[None, :] - 0.08 * xs[None, :]
    grid[:, 0] = hinge  # exact hinge positions for the weld
    idx = torch.arange(n * (n_span + 1)).reshape(n, n_span + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = torch.cat(
        [torch.stack([a, b, d], -1).reshape(-1, 3), torch.stack([a, d, c], -1).reshape(-1, 3)]
    )
    verts = grid.reshape(-1, 3)
    normal = torch.linalg.cross(
        verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]]
    )
    flip = normal[:, 1] < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    s, tt = torch.meshgrid(torch.linspace(0, 1, n), xs, indexing="ij")
    uv = torch.stack([tt, s], -1).reshape(-1, 2)
    return verts, faces, uv, idx


# ----------------------------------------------------------------------------- assembly


def _weld(
    v1: Tensor, f1: Tensor, uv1: Tensor, uvf1: Tensor,
    v2: Tensor, f2: Tensor, uv2: Tensor, uvf2: Tensor,
    merge2: Tensor, onto1: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
    """Join mesh 2 to mesh 1, welding vertices ``merge2`` of mesh 2 onto ``onto1`` of mesh 1.

    Returns vertices, faces, uvs, uv_faces of the joined mesh and a (V,) bool mask of the
    vertices that came only from mesh 2 (welded ones count as mesh 1's).
    """
    n1, n2 = v1.shape[0], v2.shape[0]
    keep = torch.ones(n2, dtype=torch.bool)
    keep[merge2] = False
    new_index = torch.full((n2,), -1, dtype=torch.long)
    new_index[keep] = n1 + torch.arange(int(keep.sum()))
    new_index[merge2] = onto1
    vertices = torch.cat([v1, v2[keep]])
    faces = torch.cat([f1, new_index[f2]])
    uvs = torch.cat([uv1, uv2])
    uv_faces = torch.cat([uvf1, uvf2 + uv1.shape[0]])
    second = torch.zeros(vertices.shape[0], dtype=torch.bool)
    second[n1:] = True
    return vertices, faces, uvs, uv_faces, second


def _to_region(uv: Tensor, region: tuple[float, float, float, float]) -> Tensor:
    """UVs (T,2) in [0,1]² mapped into the atlas rectangle (u0, v0, u1, v1)."""
    u0, v0, u1, v1 = region
    return torch.stack([u0 + (u1 - u0) * uv[:, 0], v0 + (v1 - v0) * uv[:, 1]], -1).to(torch.float32)


def _per_corner(uv: Tensor) -> tuple[Tensor, Tensor]:
    """Per-corner UVs (F,3,2) → deduplicated uvs (T,2) and uv_faces (F,3)."""
    flat = uv.reshape(-1, 2)
    key = np.round(flat.numpy().astype(np.float64) * 1e6).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    uvs = flat[torch.from_numpy(first)].to(torch.float32)
    return uvs, torch.from_numpy(inverse.reshape(-1, 3).astype(np.int64))


def _cylinder_uvs(
    vertices: Tensor, faces: Tensor, region: tuple[float, float, float, float]
) -> tuple[Tensor, Tensor]:
    """Cylindrical UVs about the Y axis (u: angle, v: height) into ``region``; caps on its bottom strip.

    Faces across the seam get u beyond 1 on their low side, so no face spans the whole atlas.
    """
    p = vertices[faces].double()  # (F,3,3)
    lo, hi = vertices[:, 1].min().double(), vertices[:, 1].max().double()
    theta = torch.atan2(p[..., 0], p[..., 2]) % (2 * math.pi)
    radial = torch.sqrt(p[..., 0] ** 2 + p[..., 2] ** 2)
    on_axis = radial < 1e-6 * float(hi - lo)
    # a corner on the axis (a cap's center) takes its face's mean angle
    theta_ok = torch.where(on_axis, torch.nan, theta)
    wrap = (theta_ok.nan_to_num(0.0).amax(1) - theta_ok.nan_to_num(7.0).amin(1)) > math.pi
    theta = torch.where(wrap[:, None] & (theta < math.pi), theta + 2 * math.pi, theta)
    mean = torch.where(on_axis, 0.0, theta).sum(1) / (~on_axis).sum(1).clamp_min(1)
    theta = torch.where(on_axis, mean[:, None], theta)
    u = theta / (2 * math.pi)
    v = (p[..., 1] - lo) / (hi - lo)
    is_cap = on_axis.any(1)
    # caps: squeezed into the lowest 3 % of the region so they take texture from a band
    v = torch.where(is_cap[:, None], 0.03 * radial / radial.max(), v)
    u = u.clamp(0.0, 1.0)
    uv = torch.stack([u, v], -1)
    return _per_corner(_to_region(uv.reshape(-1, 2), region).reshape(-1, 3, 2))


def _box_uvs(
    vertices: Tensor,
    faces: Tensor,
    region: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0),
) -> tuple[Tensor, Tensor]:
    """Box-projected UVs: each face projected along its dominant normal axis, into ``region``.

    The six projection directions get their own cells of a 3×2 grid inside ``region``.
    """
    p = vertices[faces].double()  # (F,3,3)
    normal = torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    axis = normal.abs().argmax(1)  # (F,)
    positive = normal.gather(1, axis[:, None]).squeeze(1) >= 0
    lo = vertices.min(0).values.double()
    ext = (vertices.max(0).values.double() - lo).clamp_min(1e-12)
    q = (p - lo) / ext  # (F,3,3) in [0,1]
    uv = torch.empty(p.shape[0], 3, 2, dtype=torch.float64)
    for k in range(3):
        a, b = [(1, 2), (0, 2), (0, 1)][k]
        sel = axis == k
        uv[sel, :, 0], uv[sel, :, 1] = q[sel][..., a], q[sel][..., b]
    cell = axis * 2 + (~positive).long()  # 0..5
    cu, cv = (cell % 3).double(), (cell // 3).double()
    uv[..., 0] = (cu[:, None] + 0.05 + 0.9 * uv[..., 0]) / 3.0
    uv[..., 1] = (cv[:, None] + 0.05 + 0.9 * uv[..., 1]) / 2.0
    return _per_corner(_to_region(uv.reshape(-1, 2), region).reshape(-1, 3, 2))


# ----------------------------------------------------------------------------- textures
# Painters take texel coordinates s, t in [0,1] (arrays (H,W), t = 0 at the bottom, as UV v)
# and return RGB (H,W,3) in [0,1].


def _texture(painter) -> Tensor:
    """A (H,W,3) float32 texture painted over the whole UV square (row 0 at the top, v = 1)."""
    return _texture_atlas([((0.0, 0.0, 1.0, 1.0), painter)])


def _texture_atlas(regions) -> Tensor:
    """A texture with one painter per atlas rectangle (u0, v0, u1, v1); the rest mid-grey."""
    n = _TEXTURE_SIZE
    u = (np.arange(n) + 0.5) / n
    v = 1.0 - (np.arange(n) + 0.5) / n  # row 0 is the top of the image: v = 1
    U, V = np.meshgrid(u, v, indexing="xy")
    img = np.full((n, n, 3), 0.5)
    for (u0, v0, u1, v1), painter in regions:
        inside = (U >= u0) & (U <= u1) & (V >= v0) & (V <= v1)
        s = np.clip((U - u0) / (u1 - u0), 0, 1)
        t = np.clip((V - v0) / (v1 - v0), 0, 1)
        img[inside] = np.asarray(painter(s, t))[inside]
    return torch.from_numpy(np.clip(img, 0, 1).astype(np.float32))


def _checker(s, t, nu: int, nv: int, c0, c1):
    odd = (np.floor(s * nu) + np.floor(t * nv)) % 2 == 1
    return np.where(odd[..., None], np.asarray(c1), np.asarray(c0))


def _bands(t, n: int, dark: float):
    """Brightness (H,W): 1 with thin darker rings every 1/n."""
    return np.where((t * n) % 1.0 < 0.12, dark, 1.0)


def _rings(s, t, n: int, c0, c1):
    return np.where(((t * n) % 1.0 < 0.5)[..., None], np.asarray(c0), np.asarray(c1))


def _flag_pattern(s, t):
    """Red and white stripes, a blue canton with a checker of white spots, a yellow disc."""
    red, white, blue, yellow = (
        np.asarray(c)
        for c in ((0.8, 0.1, 0.12), (0.97, 0.97, 0.95), (0.1, 0.2, 0.6), (0.98, 0.8, 0.1))
    )
    img = np.where(((np.floor(t * 7) % 2) == 0)[..., None], red, white)
    canton = (s < 0.4) & (t > 0.5)
    spots = ((np.floor(s * 10) + np.floor(t * 8)) % 2 == 0) & canton
    img = np.where(canton[..., None], blue, img)
    img = np.where(spots[..., None], 0.7 * white + 0.3 * blue, img)
    disc = (s - 0.72) ** 2 + ((t - 0.3) * 0.6) ** 2 < 0.012
    return np.where(disc[..., None], yellow, img)


def _wing_pattern(s, t):
    """Feather-like stripes along the span with darker tips."""
    base = np.where(
        ((t * 9) % 1.0 < 0.5)[..., None],
        np.asarray((0.95, 0.55, 0.2)),
        np.asarray((0.98, 0.85, 0.55)),
    )
    tip = np.clip((s - 0.6) / 0.4, 0, 1)[..., None]
    return base * (1 - 0.6 * tip) + np.asarray((0.15, 0.1, 0.1)) * 0.6 * tip
