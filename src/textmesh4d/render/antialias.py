"""Analytic antialiasing of silhouette edges, which makes images differentiable w.r.t. silhouette vertices.

:func:`antialias` blends the colors of neighbouring pixels that show different faces by
the coverage of the silhouette edge between them, walking to that edge across the faces'
neighbours (:func:`.rasterizer.edge_topology`). On float32/float64 CPU tensors the
compiled kernels (:func:`.cpu.silhouette_pairs`, :class:`.cpu.Antialias`) follow the same
rules pair by pair.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from textmesh4d.errors import RenderError
from textmesh4d.render.rasterizer import (
    Backend,
    Fragments,
    cpu_kernels_for,
    cross2,
    face_topology,
    homogeneous_pixels,
)

MAX_WALK = 32
"""Default number of faces :func:`antialias` follows toward a silhouette edge."""


def antialias(
    color: Tensor,
    frags: Fragments,
    pos: Tensor,
    faces: Tensor,
    *,
    topology: Tensor | None = None,
    max_walk: int = MAX_WALK,
    backend: Backend = "auto",
) -> Tensor:
    """Blend color (B,H,W,C) across silhouette edges with analytic coverage.

    For each pair of horizontally or vertically adjacent pixels that show different faces,
    the segment between the two pixel centers is followed from the nearer pixel's face
    across shared edges (at most ``max_walk`` faces, for thin faces seen at grazing angles)
    until it leaves the surface through a silhouette edge: a boundary edge, or one whose
    neighbor faces the other way. Where that edge runs closer to perpendicular to the pair
    than along it (so every edge is counted once), its crossing point t ∈ [0, 1] gives the
    coverage: the far pixel gets (t − ½) of the near color when t > ½, else the near pixel
    gets (½ − t) of the far color. t depends on the edge's projected vertices, so the result
    is differentiable w.r.t. pos (B,V,4) (clip space) as well as color.
    ``topology`` (F,3) from :func:`edge_topology` may be passed to reuse it across calls.
    ``backend`` as in :func:`rasterize`: the compiled kernels
    (:func:`.cpu.silhouette_pairs`, :class:`.cpu.Antialias`) follow the same
    rules pair by pair.
    """
    b, h, w, c = color.shape
    if (b, h, w) != (frags.batch, *frags.resolution):
        raise RenderError(
            f"color {tuple(color.shape)} does not match the fragments {frags.batch, *frags.resolution}"
        )
    if pos.ndim == 2:
        pos = pos[None]
    faces = faces.long().to(color.device)
    kernels = cpu_kernels_for(color, backend)
    if topology is None:
        topology = face_topology(faces, kernels)
    n_faces = faces.shape[0]
    face_id = frags.face_id.reshape(-1)
    depth = torch.full((b * h * w,), math.inf, dtype=frags.view_depth.dtype, device=color.device)
    depth[frags.pixel] = frags.view_depth.detach()
    flat = color.reshape(-1, c)

    # projected vertices in pixel units (differentiable), winding and validity per face
    n_verts = pos.shape[1]
    hv_all = homogeneous_pixels(pos.expand(b, -1, -1), (h, w))  # (B,V,3)
    cw = hv_all[..., 2]
    proj = (hv_all[..., :2] / torch.where(cw > 0, cw, torch.ones_like(cw))[..., None]).reshape(
        -1, 2
    )
    proj_fixed = proj.detach()
    if kernels is not None:
        pairs = kernels.silhouette_pairs(
            face_id.reshape(b, h, w).numpy(),
            depth.reshape(b, h, w).numpy(),
            proj_fixed.reshape(b, n_verts, 2).contiguous().numpy(),
            cw.detach().contiguous().numpy(),
            faces.contiguous().numpy(),
            topology.long().contiguous().numpy(),
            max_walk,
        )
        out = kernels.Antialias.apply(flat, proj, torch.from_numpy(pairs), (h, w))
        return out.reshape(b, h, w, c)
    with torch.no_grad():
        pv = (
            proj_fixed.reshape(b, n_verts, 2)
            .index_select(1, faces.reshape(-1))
            .reshape(b, -1, 3, 2)
        )
        d1, d2 = pv[..., 1, :] - pv[..., 0, :], pv[..., 2, :] - pv[..., 0, :]
        orient = torch.sign(cross2(d1, d2)).reshape(-1)  # (B·F,)
        front = (
            (cw.detach().index_select(1, faces.reshape(-1)).reshape(b, -1, 3) > 0)
            .all(-1)
            .reshape(-1)
        )
    edge_ends = faces[:, [1, 2, 0, 2, 0, 1]]  # (F,6): edge i runs from corner i+1 to corner i+2

    def edge_values(view: Tensor, face: Tensor, p0: Tensor, p1: Tensor) -> tuple[Tensor, Tensor]:
        """Edge functions (P,3) of faces (P,) at the segment ends p0, p1 (P,2), inside positive."""
        ends = edge_ends.index_select(0, face) + (view * n_verts)[:, None]
        xy = proj_fixed.index_select(0, ends.reshape(-1)).reshape(-1, 2, 3, 2)
        va, vb = xy[:, 0], xy[:, 1]
        d = vb - va
        s = orient.index_select(0, view * n_faces + face)[:, None]

        def at(p: Tensor) -> Tensor:
            q = p[:, None, :] - va
            return s * (d[..., 0] * q[..., 1] - d[..., 1] * q[..., 0])

        return at(p0), at(p1)

    def center(p: Tensor) -> Tensor:
        rem = p % (h * w)
        row = torch.div(rem, w, rounding_mode="floor")
        return torch.stack([rem - row * w, row], -1).to(proj.dtype) + 0.5

    def take(x: Tensor, index: Tensor) -> Tensor:
        return x.index_select(0, index)

    fid = face_id.reshape(b, h, w)
    topo_flat = topology.reshape(-1)
    deltas, targets = [], []
    for axis in range(2):
        # pixel pairs (p_a, p_b = p_a + step) that show different faces
        if axis == 0:
            differ = torch.nn.functional.pad(fid[:, :, :-1] != fid[:, :, 1:], (0, 1))
            step = 1
        else:
            differ = torch.nn.functional.pad(fid[:, :-1, :] != fid[:, 1:, :], (0, 0, 0, 1))
            step = w
        p_a = differ.reshape(-1).nonzero().squeeze(1)
        p_b = p_a + step
        f_a, f_b = take(face_id, p_a), take(face_id, p_b)
        # neighbors across a shared edge with the same winding: an interior edge, no silhouette
        view_ab = torch.div(p_a, h * w, rounding_mode="floor") * n_faces
        fa0, fb0 = f_a.clamp_min(0), f_b.clamp_min(0)
        adjacent = (take(topology, fa0) == f_b[:, None]).any(-1)
        same = take(orient, view_ab + fa0) == take(orient, view_ab + fb0)
        pairs = (~((f_a >= 0) & (f_b >= 0) & adjacent & same)).nonzero().squeeze(1)
        p_a, p_b = take(p_a, pairs), take(p_b, pairs)
        a_near = take(depth, p_a) <= take(depth, p_b)
        p_in = torch.where(a_near, p_a, p_b)
        p_out = torch.where(a_near, p_b, p_a)
        view = torch.div(p_in, h * w, rounding_mode="floor")
        c_in, c_out = center(p_in), center(p_out)
        f_out = take(face_id, p_out)
        # walk across shared edges until the segment leaves the surface (no autograd);
        # each step works on the pairs still walking only
        hit_face = take(face_id, p_in)
        hit_edge = torch.zeros_like(hit_face)
        found = torch.zeros(len(p_in), dtype=torch.bool, device=color.device)
        walking = take(front, view * n_faces + hit_face).nonzero().squeeze(1)
        cur = take(hit_face, walking)
        for _ in range(max_walk):
            if len(walking) == 0:
                break
            w_view = take(view, walking)
            e0, e1 = edge_values(w_view, cur, take(c_in, walking), take(c_out, walking))
            leaving = e1 < e0
            t_x = torch.where(
                leaving,
                e0 / (e0 - e1).where(leaving, torch.ones_like(e1)),
                torch.full_like(e0, math.inf),
            )
            t_exit, edge = t_x.min(-1)
            exits = t_exit <= 1.0  # else the segment ends on this face
            nb = take(topo_flat, cur * 3 + edge)
            g_nb = w_view * n_faces + nb.clamp_min(0)
            same_side = (
                (nb >= 0)
                & (take(orient, g_nb) == take(orient, w_view * n_faces + cur))
                & take(front, g_nb)
            )
            stop = (exits & ~same_side).nonzero().squeeze(1)
            hit = take(walking, stop)
            found[hit] = True
            hit_face[hit] = take(cur, stop)
            hit_edge[hit] = take(edge, stop)
            go_on = (exits & same_side & (nb != take(f_out, walking))).nonzero().squeeze(1)
            walking, cur = take(walking, go_on), take(nb, go_on)
        idx = found.nonzero().squeeze(1)
        if len(idx) == 0:
            continue
        v_i, f_i, k_i = take(view, idx), take(hit_face, idx), take(hit_edge, idx)
        ends = (
            edge_ends.index_select(0, f_i).gather(1, torch.stack([k_i, k_i + 3], -1))
            + (v_i * n_verts)[:, None]
        )
        va, vb = take(proj, ends[:, 0]), take(proj, ends[:, 1])  # (P,2) differentiable
        d = vb - va
        # horizontal pairs take steep edges, vertical pairs flat ones: each edge counted once
        steep = d[:, 1].detach().abs() >= d[:, 0].detach().abs()
        keep = (steep if axis == 0 else ~steep).nonzero().squeeze(1)
        if len(keep) == 0:
            continue
        idx, va, vb, d = take(idx, keep), take(va, keep), take(vb, keep), take(d, keep)

        e_i = cross2(d, take(c_in, idx) - va)
        e_o = cross2(d, take(c_out, idx) - va)
        t = (e_i / (e_i - e_o)).clamp(0.0, 1.0)[:, None]
        q_in, q_out = take(p_in, idx), take(p_out, idx)
        col_in, col_out = take(flat, q_in), take(flat, q_out)
        far_side = t > 0.5
        # far pixel gains (t − ½) of the near color; near pixel gains (½ − t) of the far color
        deltas.append(
            torch.where(far_side, (t - 0.5) * (col_in - col_out), (0.5 - t) * (col_out - col_in))
        )
        targets.append(torch.where(far_side.squeeze(1), q_out, q_in))
    if not deltas:
        return color.clone()
    out = flat.index_add(0, torch.cat(targets), torch.cat(deltas).to(flat.dtype))
    return out.reshape(b, h, w, c)
