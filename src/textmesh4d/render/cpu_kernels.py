"""Compiled CPU kernels of the rasterizer (numba), used by :mod:`.rasterizer` and the facade
for float32/float64 CPU tensors; the PyTorch code in :mod:`.rasterizer` is the reference.

- :func:`zbuffer` — visibility: the covered pixels and their visible face (no gradient).
- :class:`Barycentrics` — perspective-correct barycentrics and view depth of the winning
  faces, recomputed from the clip positions as the PyTorch path does (nvdiffrast's design),
  with a compiled backward.
- :func:`interpolate_values` — gather and weighting of vertex or face-varying attributes,
  with a compiled backward.
- :func:`edge_topology`, :func:`silhouette_pairs`, :class:`Antialias` — the face across each
  edge, the pixel pairs and silhouette edges of ``antialias``, and its analytic blend with a
  compiled backward.
- :class:`Shade` — the facade's interpolation of normals and albedo, normalization and
  shading per fragment in one pass, with a compiled backward.
- :class:`Composite` — fragments over the background with an alpha channel.
- :class:`GeometryImage` — the dense normal and depth images of the fragments.

:func:`zbuffer` follows exactly the coverage and depth rules of the PyTorch path
(``rasterizer._zbuffer``), evaluated in the same floating-point operations in the same
order, so both give the same face ids bit for bit:

- a face's homogeneous edge functions ``D_i = E_i0·x + E_i1·y + E_i2`` (image-centered
  pixel coordinates, ``E_i = h_j × h_k``, oriented by the sign of the determinant) are
  evaluated at pixel centers inside the face's pixel bounding box as
  ``(E_i1·y + E_i2) + E_i0·x``; a pixel is covered iff all three are ≥ 0, so a center on a
  shared edge is covered by both faces (exactly negated values) and the depth test picks one;
- the inverse view depth is the plane ``ΣE_i/|det|`` evaluated from the anchor of the block
  of the PyTorch path that holds the pixel (block sides from ``sizes``), then tested against
  [1/far, 1/near]; the nearest face wins, compared in float32, ties to the lower face index;
- faces that straddle the eye plane get the whole screen as their box (pixels are still
  tested exactly), faces entirely nearer than ``near`` or farther than ``far``, degenerate
  faces (zero determinant) and faces with non-finite coefficients are dropped.

The kernels are serial. The z-buffer is organised as independent tasks (views × bands of
8 rows, each owning its rows), ready for ``prange``, but with numba's default OpenMP
threading layer every parallel region next to PyTorch's own OpenMP cost about 30 ms of CPU
and wall time per call on the development machine (2 cores, torch at one thread): five times
a whole 128² render. The workqueue layer avoids that, but it is process-wide configuration.
Serial kernels also compile in about half the time. Kernels are compiled once per machine
and dtype into numba's cache (``cache=True``).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit
from torch import Tensor

ROWS_PER_BAND = 8
"""Image rows per rasterization task (a task owns its rows: tasks are independent)."""


@njit(cache=True)
def _block_side(extent: int, sizes: np.ndarray) -> int:
    """Smallest block side ≥ extent (the largest when none is), as the PyTorch path's bucketize."""
    for s in sizes:
        if s >= extent:
            return s
    return sizes[-1]


@njit(cache=True)
def zbuffer(hv, faces, resolution, consts, sizes):
    """(pixel (N,), face (N,)) int64: the covered pixels' flat indices ``b·H·W + r·W + c`` in
    ascending order and the visible face at each.

    hv: (B,V,3) float homogeneous pixel coordinates (X, Y, w) of the vertices (X/w the
    column, Y/w the row). faces: (F,3) int64. resolution: (2,) int64 (H, W).
    consts: (4,) in hv's dtype: near, far, 1/far, 1/near. sizes: (S,) int64 block sides,
    ascending.
    """
    n_views = hv.shape[0]
    n_faces = faces.shape[0]
    h, w = resolution[0], resolution[1]
    dt = hv.dtype.type
    near, far, inv_lo, inv_hi = consts[0], consts[1], consts[2], consts[3]
    half_w, half_h = dt(w / 2.0), dt(h / 2.0)
    half, limit = dt(0.5), dt(max(w, h) + 1)
    n_faces_all = n_views * n_faces
    face_id = np.full((n_views, h, w), -1, np.int64)
    boxes = np.empty((n_faces_all, 6), np.int64)  # c0, r0, c1, r1, block side x, block side y
    coef = np.empty((n_faces_all, 12), hv.dtype)  # E (edge-major), then the inverse-depth plane
    valid = np.zeros(n_faces_all, np.bool_)
    for g in range(n_faces_all):
        v = g // n_faces
        f = g - v * n_faces
        k0, k1, k2 = faces[f, 0], faces[f, 1], faces[f, 2]
        x0, x1, x2 = hv[v, k0, 0], hv[v, k1, 0], hv[v, k2, 0]
        y0, y1, y2 = hv[v, k0, 1], hv[v, k1, 1], hv[v, k2, 1]
        w0, w1, w2 = hv[v, k0, 2], hv[v, k1, 2], hv[v, k2, 2]
        w_min = min(min(w0, w1), w2)
        w_max = max(max(w0, w1), w2)
        if not (w_max >= near and w_min <= far):
            continue
        if w_min > 0:
            px0, px1, px2 = x0 / w0, x1 / w1, x2 / w2
            py0, py1, py2 = y0 / w0, y1 / w1, y2 / w2
            lo_x, hi_x = min(min(px0, px1), px2), max(max(px0, px1), px2)
            lo_y, hi_y = min(min(py0, py1), py2), max(max(py0, py1), py2)
            if math.isnan(px0) or math.isnan(px1) or math.isnan(px2):
                lo_x, hi_x = dt(0.0), limit
            if math.isnan(py0) or math.isnan(py1) or math.isnan(py2):
                lo_y, hi_y = dt(0.0), limit
        else:  # straddles the eye plane: the whole screen, clipped per pixel
            lo_x = lo_y = dt(0.0)
            hi_x = hi_y = limit
        lo_x, hi_x = min(max(lo_x, dt(-1.0)), limit), min(max(hi_x, dt(-1.0)), limit)
        lo_y, hi_y = min(max(lo_y, dt(-1.0)), limit), min(max(hi_y, dt(-1.0)), limit)
        # pixel (r, c) has its center at (c + ½, r + ½)
        c0 = max(int(math.ceil(lo_x - half)), 0)
        r0 = max(int(math.ceil(lo_y - half)), 0)
        c1 = min(int(math.floor(hi_x - half)), w - 1)
        r1 = min(int(math.floor(hi_y - half)), h - 1)
        if c1 < c0 or r1 < r0:
            continue
        cx0, cx1, cx2 = x0 - half_w * w0, x1 - half_w * w1, x2 - half_w * w2
        cy0, cy1, cy2 = y0 - half_h * w0, y1 - half_h * w1, y2 - half_h * w2
        # E_i = h_j × h_k as (coefficient of x, of y, constant), edge i opposite corner i
        e = coef[g]
        e[0], e[1], e[2] = cy1 * w2 - w1 * cy2, w1 * cx2 - cx1 * w2, cx1 * cy2 - cy1 * cx2
        e[3], e[4], e[5] = cy2 * w0 - w2 * cy0, w2 * cx0 - cx2 * w0, cx2 * cy0 - cy2 * cx0
        e[6], e[7], e[8] = cy0 * w1 - w0 * cy1, w0 * cx1 - cx0 * w1, cx0 * cy1 - cy0 * cx1
        det = cx0 * e[0] + cy0 * e[1] + w0 * e[2]
        finite = True
        for i in range(9):
            finite = finite and math.isfinite(e[i])
        if det == 0 or not finite:
            continue
        if det < 0:
            for i in range(9):
                e[i] = -e[i]
        adet = abs(det)
        for c in range(3):
            e[9 + c] = (e[c] + e[3 + c] + e[6 + c]) / adet
        boxes[g, 0], boxes[g, 1], boxes[g, 2], boxes[g, 3] = c0, r0, c1, r1
        boxes[g, 4] = _block_side(c1 - c0 + 1, sizes)
        boxes[g, 5] = _block_side(r1 - r0 + 1, sizes)
        valid[g] = True

    # bin the faces of each view into bands of rows (CSR lists, faces in index order)
    n_bands = (h + ROWS_PER_BAND - 1) // ROWS_PER_BAND
    counts = np.zeros(n_views * n_bands + 1, np.int64)
    for v in range(n_views):
        for f in range(n_faces):
            g = v * n_faces + f
            if valid[g]:
                for band in range(boxes[g, 1] // ROWS_PER_BAND, boxes[g, 3] // ROWS_PER_BAND + 1):
                    counts[v * n_bands + band + 1] += 1
    offsets = np.cumsum(counts)
    members = np.empty(offsets[-1], np.int64)
    for v in range(n_views):
        fill = offsets[v * n_bands : (v + 1) * n_bands].copy()
        for f in range(n_faces):
            g = v * n_faces + f
            if valid[g]:
                for band in range(boxes[g, 1] // ROWS_PER_BAND, boxes[g, 3] // ROWS_PER_BAND + 1):
                    members[fill[band]] = f
                    fill[band] += 1

    for task in range(n_views * n_bands):
        v = task // n_bands
        band = task - v * n_bands
        row_lo = band * ROWS_PER_BAND
        row_hi = min(row_lo + ROWS_PER_BAND, h) - 1
        best = np.full((ROWS_PER_BAND, w), -np.inf, np.float32)
        for m in range(offsets[task], offsets[task + 1]):
            f = members[m]
            g = v * n_faces + f
            c0, r0, c1, r1, sx, sy = (
                boxes[g, 0],
                boxes[g, 1],
                boxes[g, 2],
                boxes[g, 3],
                boxes[g, 4],
                boxes[g, 5],
            )
            ex0, ey0, ez0, ex1, ey1, ez1 = (
                coef[g, 0],
                coef[g, 1],
                coef[g, 2],
                coef[g, 3],
                coef[g, 4],
                coef[g, 5],
            )
            ex2, ey2, ez2 = coef[g, 6], coef[g, 7], coef[g, 8]
            px, py, pz = coef[g, 9], coef[g, 10], coef[g, 11]
            for r in range(max(r0, row_lo), min(r1, row_hi) + 1):
                y = dt(r + 0.5 - h / 2.0)
                row0 = ey0 * y + ez0
                row1 = ey1 * y + ez1
                row2 = ey2 * y + ez2
                anchor_r = r0 + ((r - r0) // sy) * sy
                y0 = dt(anchor_r + 0.5 - h / 2.0)
                iy = dt(r - anchor_r)
                # the inverse depth from each block's anchor, as the PyTorch path evaluates it
                for anchor_c in range(c0, c1 + 1, sx):
                    x0 = dt(anchor_c + 0.5 - w / 2.0)
                    at_anchor = px * x0 + py * y0 + pz
                    for c in range(anchor_c, min(anchor_c + sx, c1 + 1)):
                        x = dt(c + 0.5 - w / 2.0)
                        if row0 + ex0 * x < 0 or row1 + ex1 * x < 0 or row2 + ex2 * x < 0:
                            continue
                        inv = at_anchor + px * dt(c - anchor_c) + py * iy
                        if not (inv >= inv_lo and inv <= inv_hi):
                            continue
                        key = np.float32(inv)
                        slot = best[r - row_lo, c]
                        if key > slot or (key == slot and f < face_id[v, r, c]):
                            best[r - row_lo, c] = key
                            face_id[v, r, c] = f

    # compact the covered pixels, band by band (bands in order: ascending flat indices)
    covered = np.zeros(n_views * n_bands + 1, np.int64)
    for task in range(n_views * n_bands):
        v = task // n_bands
        row_lo = (task - v * n_bands) * ROWS_PER_BAND
        n = 0
        for r in range(row_lo, min(row_lo + ROWS_PER_BAND, h)):
            for c in range(w):
                n += face_id[v, r, c] >= 0
        covered[task + 1] = n
    starts = np.cumsum(covered)
    pixel = np.empty(starts[-1], np.int64)
    face = np.empty(starts[-1], np.int64)
    for task in range(n_views * n_bands):
        v = task // n_bands
        row_lo = (task - v * n_bands) * ROWS_PER_BAND
        k = starts[task]
        for r in range(row_lo, min(row_lo + ROWS_PER_BAND, h)):
            for c in range(w):
                if face_id[v, r, c] >= 0:
                    pixel[k] = (v * h + r) * w + c
                    face[k] = face_id[v, r, c]
                    k += 1
    return pixel, face


@njit(cache=True, inline="always")
def _fragment_edges(hv, faces, face, pixel, resolution):
    """A fragment's view, corner vertices, pixel center (row pr, column pc) and the corners'
    homogeneous coordinates shifted to that center (x_i, y_i), shared by both passes."""
    h, w = resolution[0], resolution[1]
    dt = hv.dtype.type
    v = pixel // (h * w)
    rem = pixel - v * (h * w)
    pr = dt(rem // w) + dt(0.5)
    pc = dt(rem % w) + dt(0.5)
    a, b, c = faces[face, 0], faces[face, 1], faces[face, 2]
    x0 = hv[v, a, 0] - pc * hv[v, a, 2]
    x1 = hv[v, b, 0] - pc * hv[v, b, 2]
    x2 = hv[v, c, 0] - pc * hv[v, c, 2]
    y0 = hv[v, a, 1] - pr * hv[v, a, 2]
    y1 = hv[v, b, 1] - pr * hv[v, b, 2]
    y2 = hv[v, c, 1] - pr * hv[v, c, 2]
    return v, a, b, c, pr, pc, x0, x1, x2, y0, y1, y2


@njit(cache=True)
def _barycentrics_forward(hv, faces, face, pixel, resolution, bary, view_depth):
    """Perspective-correct barycentrics bary (N,3) and view depth (N,) of fragments.

    hv: (B,V,3) homogeneous pixel coordinates; faces: (F,3) int64; face, pixel: (N,) int64
    visible face and flat pixel index of each fragment. As the PyTorch path: ``D_i`` from
    coordinates shifted to the pixel center, ``bary = D / ΣD``.
    """
    for n in range(face.shape[0]):
        v, a, b, c, pr, pc, x0, x1, x2, y0, y1, y2 = _fragment_edges(
            hv, faces, face[n], pixel[n], resolution
        )
        d0, d1, d2 = x1 * y2 - y1 * x2, x2 * y0 - y2 * x0, x0 * y1 - y0 * x1
        s = d0 + d1 + d2
        b0, b1, b2 = d0 / s, d1 / s, d2 / s
        bary[n, 0], bary[n, 1], bary[n, 2] = b0, b1, b2
        view_depth[n] = b0 * hv[v, a, 2] + b1 * hv[v, b, 2] + b2 * hv[v, c, 2]


@njit(cache=True)
def _barycentrics_backward(
    hv, faces, face, pixel, resolution, bary, grad_bary, grad_depth, grad_hv
):
    """Accumulate into grad_hv (B,V,3) the gradient of :func:`_barycentrics_forward`'s outputs."""
    for n in range(face.shape[0]):
        v, a, b, c, pr, pc, x0, x1, x2, y0, y1, y2 = _fragment_edges(
            hv, faces, face[n], pixel[n], resolution
        )
        s = (x1 * y2 - y1 * x2) + (x2 * y0 - y2 * x0) + (x0 * y1 - y0 * x1)
        b0, b1, b2 = bary[n, 0], bary[n, 1], bary[n, 2]
        gz = grad_depth[n]
        # depth = Σ b_i·w_i: its gradient reaches the barycentrics and the w_i directly
        g0 = grad_bary[n, 0] + gz * hv[v, a, 2]
        g1 = grad_bary[n, 1] + gz * hv[v, b, 2]
        g2 = grad_bary[n, 2] + gz * hv[v, c, 2]
        mean = g0 * b0 + g1 * b1 + g2 * b2
        # b_i = D_i / ΣD: ∂L/∂D_j = (g_j − Σ g_i·b_i) / ΣD
        e0, e1, e2 = (g0 - mean) / s, (g1 - mean) / s, (g2 - mean) / s
        gx0 = e1 * -y2 + e2 * y1
        gx1 = e0 * y2 + e2 * -y0
        gx2 = e0 * -y1 + e1 * y0
        gy0 = e1 * x2 + e2 * -x1
        gy1 = e0 * -x2 + e2 * x0
        gy2 = e0 * x1 + e1 * -x0
        grad_hv[v, a, 0] += gx0
        grad_hv[v, b, 0] += gx1
        grad_hv[v, c, 0] += gx2
        grad_hv[v, a, 1] += gy0
        grad_hv[v, b, 1] += gy1
        grad_hv[v, c, 1] += gy2
        grad_hv[v, a, 2] += -pc * gx0 - pr * gy0 + gz * b0
        grad_hv[v, b, 2] += -pc * gx1 - pr * gy1 + gz * b1
        grad_hv[v, c, 2] += -pc * gx2 - pr * gy2 + gz * b2


@njit(cache=True)
def _interpolate_forward(weights, attr, index, out):
    """out (N,C) = Σ_k weights[n,k]·attr[index[n,k]] for weights (N,3), attr (R,C), index (N,3)."""
    n_ch = attr.shape[1]
    for n in range(index.shape[0]):
        a, b, c = index[n, 0], index[n, 1], index[n, 2]
        w0, w1, w2 = weights[n, 0], weights[n, 1], weights[n, 2]
        for ch in range(n_ch):
            out[n, ch] = w0 * attr[a, ch] + w1 * attr[b, ch] + w2 * attr[c, ch]


@njit(cache=True)
def _interpolate_backward(weights, attr, index, grad_out, grad_weights, grad_attr):
    """Gradients of :func:`_interpolate_forward` for its output gradient grad_out (N,C), in one
    pass: grad_weights (N,3) is written, grad_attr (R,C) accumulated into; either may be
    empty (0 rows) when not wanted."""
    n_ch = attr.shape[1]
    want_weights, want_attr = grad_weights.shape[0] > 0, grad_attr.shape[0] > 0
    for n in range(index.shape[0]):
        for k in range(3):
            row, wk = index[n, k], weights[n, k]
            acc = grad_out.dtype.type(0.0)
            for ch in range(n_ch):
                g = grad_out[n, ch]
                acc += g * attr[row, ch]
                if want_attr:
                    grad_attr[row, ch] += wk * g
            if want_weights:
                grad_weights[n, k] = acc


class Barycentrics(torch.autograd.Function):
    """Differentiable perspective-correct barycentrics and view depth of fragments (CPU).

    ``Barycentrics.apply(hv, faces, face, pixel, resolution)`` with hv (B,V,3) homogeneous
    pixel coordinates (autograd), faces (F,3) long, face and pixel (N,) long visible face and
    flat pixel index of each fragment, resolution (H, W) → bary (N,3), view_depth (N,).
    """

    @staticmethod
    def forward(ctx, hv, faces, face, pixel, resolution):
        hv_d = hv.detach().contiguous()
        bary = hv_d.new_empty((face.shape[0], 3))
        depth = hv_d.new_empty(face.shape[0])
        res = np.array(resolution, dtype=np.int64)
        arrays = (hv_d.numpy(), faces.numpy(), face.numpy(), pixel.numpy(), res)
        _barycentrics_forward(*arrays, bary.numpy(), depth.numpy())
        ctx.save_for_backward(hv_d, faces, face, pixel, bary)
        ctx.resolution = res
        return bary, depth

    @staticmethod
    def backward(ctx, grad_bary, grad_depth):
        hv, faces, face, pixel, bary = ctx.saved_tensors
        gb = torch.zeros_like(bary) if grad_bary is None else grad_bary.contiguous().to(bary.dtype)
        gz = (
            bary.new_zeros(len(bary))
            if grad_depth is None
            else grad_depth.contiguous().to(bary.dtype)
        )
        grad_hv = torch.zeros_like(hv)
        arrays = (hv.numpy(), faces.numpy(), face.numpy(), pixel.numpy(), ctx.resolution)
        _barycentrics_backward(*arrays, bary.numpy(), gb.numpy(), gz.numpy(), grad_hv.numpy())
        return grad_hv, None, None, None, None


def interpolate_values(
    weights: Tensor, attr: Tensor, index: Tensor, *, differentiable: bool = True
) -> Tensor:
    """(N,C) ``Σ_k weights[n,k]·attr[index[n,k]]`` for weights (N,3), attr (R,C), index (N,3) long.

    Differentiable w.r.t. weights and attr (backward in compiled kernels) unless
    ``differentiable`` is False.
    """
    if differentiable and torch.is_grad_enabled() and (weights.requires_grad or attr.requires_grad):
        return _Interpolate.apply(weights, attr, index)
    return _interpolated(weights.detach().contiguous(), attr.detach().contiguous(), index)


def _interpolated(weights: Tensor, attr: Tensor, index: Tensor) -> Tensor:
    """:func:`interpolate_values` of contiguous, detached weights and attr, without autograd."""
    out = attr.new_empty((index.shape[0], attr.shape[1]))
    _interpolate_forward(weights.numpy(), attr.numpy(), index.numpy(), out.numpy())
    return out


class _Interpolate(torch.autograd.Function):
    @staticmethod
    def forward(ctx, weights: Tensor, attr: Tensor, index: Tensor):
        w_c, a_c = weights.detach().contiguous(), attr.detach().contiguous()
        ctx.save_for_backward(w_c, a_c, index)
        return _interpolated(w_c, a_c, index)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        weights, attr, index = ctx.saved_tensors
        g = grad_out.contiguous().to(attr.dtype)
        grad_w = weights.new_empty(weights.shape if ctx.needs_input_grad[0] else (0, 3))
        grad_a = torch.zeros_like(attr) if ctx.needs_input_grad[1] else attr.new_empty((0, 1))
        _interpolate_backward(
            weights.numpy(), attr.numpy(), index.numpy(), g.numpy(), grad_w.numpy(), grad_a.numpy()
        )
        grad_w = grad_w if ctx.needs_input_grad[0] else None
        grad_a = grad_a if ctx.needs_input_grad[1] else None
        return grad_w, grad_a, None


@njit(cache=True)
def edge_topology(faces, n_verts):
    """(F,3) int64: the face across edge i (opposite corner i) of each face, −1 on boundaries.

    As the PyTorch ``edge_topology``: the edges of all faces are grouped by their vertex
    pair (either direction), and within a group taken in order of face·3 + edge and paired
    two by two (non-manifold edges pair their faces in that order).
    """
    n_faces = faces.shape[0]
    n_edges = 3 * n_faces
    lo = np.empty(n_edges, np.int64)
    hi = np.empty(n_edges, np.int64)
    for f in range(n_faces):
        for i in range(3):
            a, b = faces[f, (i + 1) % 3], faces[f, (i + 2) % 3]
            lo[3 * f + i], hi[3 * f + i] = min(a, b), max(a, b)
    # half-edges grouped by their lower vertex, in index order (CSR)
    start = np.zeros(n_verts + 1, np.int64)
    for e in range(n_edges):
        start[lo[e] + 1] += 1
    start = np.cumsum(start)
    fill = start[:-1].copy()
    members = np.empty(n_edges, np.int64)
    for e in range(n_edges):
        members[fill[lo[e]]] = e
        fill[lo[e]] += 1
    opposite = np.full(n_edges, -1, np.int64)
    for v in range(n_verts):
        for m in range(start[v], start[v + 1]):
            e = members[m]
            if opposite[e] >= 0:
                continue
            # the next unpaired half-edge of the same vertex pair
            for m2 in range(m + 1, start[v + 1]):
                e2 = members[m2]
                if hi[e2] == hi[e] and opposite[e2] < 0:
                    opposite[e], opposite[e2] = e2 // 3, e // 3
                    break
    return opposite.reshape(n_faces, 3)


@njit(cache=True)
def _adjacent_alike(v, fa, fb, topology, orient):
    """Whether faces fa and fb (≥ 0) of view v share an edge and wind the same way."""
    shared = topology[fa, 0] == fb or topology[fa, 1] == fb or topology[fa, 2] == fb
    return shared and orient[v, fa] == orient[v, fb]


@njit(cache=True)
def _walk_to_silhouette(v, p_in, p_out, face_id, proj, faces, topology, orient, front, max_walk):
    """(face, edge) where the segment between the centers of pixels p_in and p_out (flat
    indices into view v's image) leaves the surface, following it from p_in's face across
    shared edges; (−1, −1) when it ends on the surface or reaches p_out's face first."""
    w = face_id.shape[2]
    r_in, c_in = p_in // w, p_in % w
    r_out, c_out = p_out // w, p_out % w
    f_out = face_id[v, r_out, c_out]
    cur = face_id[v, r_in, c_in]
    if cur < 0 or not front[v, cur]:
        return -1, -1
    dt = proj.dtype.type
    ax, ay = dt(c_in) + dt(0.5), dt(r_in) + dt(0.5)
    bx, by = dt(c_out) + dt(0.5), dt(r_out) + dt(0.5)
    for _ in range(max_walk):
        s = orient[v, cur]
        t_exit = np.inf
        edge = 0
        for i in range(3):
            ka, kb = faces[cur, (i + 1) % 3], faces[cur, (i + 2) % 3]
            vax, vay = proj[v, ka, 0], proj[v, ka, 1]
            dx, dy = proj[v, kb, 0] - vax, proj[v, kb, 1] - vay
            e0 = s * (dx * (ay - vay) - dy * (ax - vax))
            e1 = s * (dx * (by - vay) - dy * (bx - vax))
            t_x = e0 / (e0 - e1) if e1 < e0 else np.inf
            if math.isnan(t_x):
                return -1, -1
            if t_x < t_exit:
                t_exit, edge = t_x, i
        if not t_exit <= 1.0:
            return -1, -1  # the segment ends on this face
        nb = topology[cur, edge]
        if not (nb >= 0 and orient[v, nb] == orient[v, cur] and front[v, nb]):
            return cur, edge
        if nb == f_out:
            return -1, -1
        cur = nb
    return -1, -1


@njit(cache=True)
def silhouette_pairs(face_id, depth, proj, cw, faces, topology, max_walk):
    """(M,4) int64 rows (p_in, p_out, a, b) of the pixel pairs that :func:`antialias_apply` blends.

    face_id: (B,H,W) int64 (−1 empty); depth: (B,H,W) view depth (inf where empty);
    proj: (B,V,2) projected vertices in pixels; cw: (B,V) clip w; faces, topology: (F,3).
    p_in/p_out are flat pixel indices (b·H·W + r·W + c) of the nearer and the farther pixel,
    a/b the rows (b·V + vertex) of the silhouette edge's ends in proj; a = −1 marks a pair
    that is not blended. Same rules as the PyTorch ``antialias``: pairs of horizontally or
    vertically adjacent pixels showing faces that are not alike neighbors; the walk of
    :func:`_walk_to_silhouette`; horizontal pairs keep steep edges, vertical pairs flat ones.
    """
    n_views, h, w = face_id.shape
    n_verts = proj.shape[1]
    n_faces = faces.shape[0]
    orient = np.zeros((n_views, n_faces), proj.dtype)
    front = np.zeros((n_views, n_faces), np.bool_)
    for g in range(n_views * n_faces):
        v = g // n_faces
        f = g - v * n_faces
        k0, k1, k2 = faces[f, 0], faces[f, 1], faces[f, 2]
        d1x, d1y = proj[v, k1, 0] - proj[v, k0, 0], proj[v, k1, 1] - proj[v, k0, 1]
        d2x, d2y = proj[v, k2, 0] - proj[v, k0, 0], proj[v, k2, 1] - proj[v, k0, 1]
        cross = d1x * d2y - d1y * d2x
        orient[v, f] = 1.0 if cross > 0 else (-1.0 if cross < 0 else 0.0)
        front[v, f] = cw[v, k0] > 0 and cw[v, k1] > 0 and cw[v, k2] > 0
    counts = np.zeros(n_views + 1, np.int64)
    for v in range(n_views):
        n = 0
        for axis in range(2):
            for r in range(h - axis):
                for c in range(w - 1 + axis):
                    fa, fb = face_id[v, r, c], face_id[v, r + axis, c + 1 - axis]
                    if fa != fb and not (
                        fa >= 0 and fb >= 0 and _adjacent_alike(v, fa, fb, topology, orient)
                    ):
                        n += 1
        counts[v + 1] = n
    offsets = np.cumsum(counts)
    pairs = np.full((offsets[-1], 4), -1, np.int64)
    for v in range(n_views):
        k = offsets[v]
        for axis in range(2):
            for r in range(h - axis):
                for c in range(w - 1 + axis):
                    r2, c2 = r + axis, c + 1 - axis
                    fa, fb = face_id[v, r, c], face_id[v, r2, c2]
                    if fa == fb or (
                        fa >= 0 and fb >= 0 and _adjacent_alike(v, fa, fb, topology, orient)
                    ):
                        continue
                    p_a, p_b = r * w + c, r2 * w + c2
                    if depth[v, r, c] <= depth[v, r2, c2]:
                        p_in, p_out = p_a, p_b
                    else:
                        p_in, p_out = p_b, p_a
                    pairs[k, 0], pairs[k, 1] = v * h * w + p_in, v * h * w + p_out
                    face, edge = _walk_to_silhouette(
                        v, p_in, p_out, face_id, proj, faces, topology, orient, front, max_walk
                    )
                    if face >= 0:
                        ka, kb = faces[face, (edge + 1) % 3], faces[face, (edge + 2) % 3]
                        dx = proj[v, kb, 0] - proj[v, ka, 0]
                        dy = proj[v, kb, 1] - proj[v, ka, 1]
                        if (abs(dy) >= abs(dx)) == (axis == 0):
                            pairs[k, 2], pairs[k, 3] = v * n_verts + ka, v * n_verts + kb
                    k += 1
    return pairs


@njit(cache=True)
def _crossing(proj, pairs, k, w, hw):
    """For pair k: t, its unclamped value, e_in, e_out and the segment/edge geometry."""
    dt = proj.dtype.type
    p_in, p_out, a, b = pairs[k, 0], pairs[k, 1], pairs[k, 2], pairs[k, 3]
    rem_in, rem_out = p_in % hw, p_out % hw
    cix, ciy = dt(rem_in % w) + dt(0.5), dt(rem_in // w) + dt(0.5)
    cox, coy = dt(rem_out % w) + dt(0.5), dt(rem_out // w) + dt(0.5)
    vax, vay = proj[a, 0], proj[a, 1]
    dx, dy = proj[b, 0] - vax, proj[b, 1] - vay
    e_i = dx * (ciy - vay) - dy * (cix - vax)
    e_o = dx * (coy - vay) - dy * (cox - vax)
    raw = e_i / (e_i - e_o)
    t = min(max(raw, dt(0.0)), dt(1.0))
    return t, raw, e_i, e_o, cix, ciy, cox, coy, vax, vay, dx, dy


@njit(cache=True)
def antialias_apply(color, proj, pairs, resolution, out):
    """Add to out (P,C) (a copy of color (P,C), P = B·H·W) the coverage blends of the pairs (M,4).

    The far pixel gains (t − ½) of the near color when the edge crosses the segment at
    t > ½, else the near pixel gains (½ − t) of the far color (from the unblended colors).
    """
    w, hw = resolution[1], resolution[0] * resolution[1]
    half = proj.dtype.type(0.5)
    for k in range(pairs.shape[0]):
        if pairs[k, 2] < 0:
            continue
        t = _crossing(proj, pairs, k, w, hw)[0]
        p_in, p_out = pairs[k, 0], pairs[k, 1]
        if t > half:
            for ch in range(color.shape[1]):
                out[p_out, ch] += (t - half) * (color[p_in, ch] - color[p_out, ch])
        else:
            for ch in range(color.shape[1]):
                out[p_in, ch] += (half - t) * (color[p_out, ch] - color[p_in, ch])


@njit(cache=True)
def antialias_backward(color, proj, pairs, resolution, grad_out, grad_color, grad_proj):
    """Accumulate the gradients of :func:`antialias_apply` into grad_color (P,C) (which
    comes as a copy of grad_out) and grad_proj (B·V,2)."""
    w, hw = resolution[1], resolution[0] * resolution[1]
    dt = proj.dtype.type
    half, zero, one = dt(0.5), dt(0.0), dt(1.0)
    for k in range(pairs.shape[0]):
        if pairs[k, 2] < 0:
            continue
        t, raw, e_i, e_o, cix, ciy, cox, coy, vax, vay, dx, dy = _crossing(proj, pairs, k, w, hw)
        p_in, p_out = pairs[k, 0], pairs[k, 1]
        g_t = zero
        if t > half:
            for ch in range(color.shape[1]):
                g = grad_out[p_out, ch]
                g_t += g * (color[p_in, ch] - color[p_out, ch])
                grad_color[p_in, ch] += (t - half) * g
                grad_color[p_out, ch] -= (t - half) * g
        else:
            for ch in range(color.shape[1]):
                g = grad_out[p_in, ch]
                g_t -= g * (color[p_out, ch] - color[p_in, ch])
                grad_color[p_out, ch] += (half - t) * g
                grad_color[p_in, ch] -= (half - t) * g
        if not (raw >= zero and raw <= one):
            continue  # clamped: t does not move with the edge
        # t = e_i / (e_i − e_o), e = d × (c − v_a) with d = v_b − v_a
        den = e_i - e_o
        g_ei = g_t * -e_o / (den * den)
        g_eo = g_t * e_i / (den * den)
        g_dx = g_ei * (ciy - vay) + g_eo * (coy - vay)
        g_dy = -(g_ei * (cix - vax) + g_eo * (cox - vax))
        g_vax = (g_ei + g_eo) * dy
        g_vay = -(g_ei + g_eo) * dx
        a, b = pairs[k, 2], pairs[k, 3]
        grad_proj[a, 0] += g_vax - g_dx
        grad_proj[a, 1] += g_vay - g_dy
        grad_proj[b, 0] += g_dx
        grad_proj[b, 1] += g_dy


class Antialias(torch.autograd.Function):
    """Differentiable silhouette blending of :func:`antialias_apply` (CPU).

    ``Antialias.apply(color, proj, pairs, resolution)`` with color (P,C) flat images
    (P = B·H·W), proj (B·V,2) projected vertices in pixels (autograd), pairs (M,4) long from
    :func:`silhouette_pairs`, resolution (H, W) → (P,C).
    """

    @staticmethod
    def forward(ctx, color: Tensor, proj: Tensor, pairs: Tensor, resolution: tuple[int, int]):
        c = color.detach().contiguous()
        p = proj.detach().contiguous().to(c.dtype)
        out = c.clone()
        res = np.array(resolution, dtype=np.int64)
        antialias_apply(c.numpy(), p.numpy(), pairs.numpy(), res, out.numpy())
        ctx.save_for_backward(c, p, pairs)
        ctx.resolution = res
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        color, proj, pairs = ctx.saved_tensors
        g = grad_out.contiguous().to(color.dtype)
        grad_color = g.clone()
        grad_proj = torch.zeros_like(proj)
        antialias_backward(
            color.numpy(),
            proj.numpy(),
            pairs.numpy(),
            ctx.resolution,
            g.numpy(),
            grad_color.numpy(),
            grad_proj.numpy(),
        )
        return grad_color, grad_proj, None, None


@njit(cache=True)
def _composite_forward(color, pixel, background, out):
    """out (P,C+1): background (B,H,W,C) with alpha 0, then color (N,C) with alpha 1 at pixel (N,)."""
    n_views, h, w, n_ch = background.shape
    for v in range(n_views):
        for r in range(h):
            for c in range(w):
                p = (v * h + r) * w + c
                for ch in range(n_ch):
                    out[p, ch] = background[v, r, c, ch]
                out[p, n_ch] = 0.0
    for n in range(pixel.shape[0]):
        p = pixel[n]
        for ch in range(n_ch):
            out[p, ch] = color[n, ch]
        out[p, n_ch] = 1.0


@njit(cache=True)
def _composite_backward(pixel, grad_out, grad_color, grad_background):
    """Gradients of :func:`_composite_forward`: grad_color (N,C) and, unless it has 0 rows,
    grad_background (P,C) (zero where a fragment covers the background)."""
    n_ch = grad_color.shape[1]
    if grad_background.shape[0] > 0:
        for p in range(grad_out.shape[0]):
            for ch in range(n_ch):
                grad_background[p, ch] = grad_out[p, ch]
    for n in range(pixel.shape[0]):
        p = pixel[n]
        for ch in range(n_ch):
            grad_color[n, ch] = grad_out[p, ch]
            if grad_background.shape[0] > 0:
                grad_background[p, ch] = 0.0


class Composite(torch.autograd.Function):
    """Fragments over a background with coverage in one pass (CPU).

    ``Composite.apply(color, pixel, background)`` with color (N,C) per fragment, pixel (N,)
    long flat pixel indices, background (B,H,W,C) (may be broadcast: zero strides) →
    (B,H,W,C+1): the color where a fragment is, the background elsewhere, and an alpha
    channel (1 at fragments, 0 elsewhere). Differentiable w.r.t. color and background.
    """

    @staticmethod
    def forward(ctx, color: Tensor, pixel: Tensor, background: Tensor):
        b, h, w, n_ch = background.shape
        c = color.detach().contiguous().to(background.dtype)
        out = c.new_empty((b * h * w, n_ch + 1))
        _composite_forward(c.numpy(), pixel.numpy(), background.detach().numpy(), out.numpy())
        ctx.save_for_backward(pixel)
        ctx.shape = (b, h, w, n_ch)
        return out.reshape(b, h, w, n_ch + 1)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        (pixel,) = ctx.saved_tensors
        b, h, w, n_ch = ctx.shape
        g = grad_out.reshape(b * h * w, n_ch + 1).contiguous()
        grad_color = g.new_empty((pixel.shape[0], n_ch))
        want_bg = ctx.needs_input_grad[2]
        grad_bg = g.new_empty((b * h * w, n_ch) if want_bg else (0, n_ch))
        _composite_backward(pixel.numpy(), g.numpy(), grad_color.numpy(), grad_bg.numpy())
        return grad_color, None, grad_bg.reshape(b, h, w, n_ch) if want_bg else None


SHADE_MODES = {"albedo": 0, "lambert": 1, "normal": 2}
"""Shading mode codes of :class:`Shade`."""


@njit(cache=True)
def _lerp(table, t, k0, k1, k2, b0, b1, b2, ch):
    """Channel ch of table (B|1,V,3), view t, interpolated over the vertices k0, k1, k2."""
    return b0 * table[t, k0, ch] + b1 * table[t, k1, ch] + b2 * table[t, k2, ch]


@njit(cache=True)
def _shade_forward(
    bary,
    faces,
    face,
    pixel,
    hw,
    normals,
    colors,
    albedo,
    points,
    eye,
    light,
    consts,
    out_color,
    out_normal,
):
    """Shade fragments: interpolated unit normals out_normal (N,3) and colors out_color (N,3).

    bary (N,3); faces (F,3) int64; face, pixel (N,) int64 visible face and flat pixel index
    (b·hw + …) of each fragment; hw: pixels per view; normals, points (B|1,V,3)
    vertex normals and positions; colors (B|1,V,3) vertex colors, or (0,V,3) to take albedo
    (N,3) per fragment, or both empty for the constant albedo consts[1]; eye (B,3); light
    (B|1,3) unit directions toward the light; consts: mode (:data:`SHADE_MODES`), gray,
    ambient. As the PyTorch path: ``normalize(Σ b·n, eps=1e-20)``, then shading.lambert
    (two-sided: flipped when facing away from the eye) or normal_color.
    """
    mode, gray, ambient = int(consts[0]), consts[1], consts[2]
    dt = bary.dtype.type
    eps, half, one, zero = dt(1e-20), dt(0.5), dt(1.0), dt(0.0)
    for n in range(bary.shape[0]):
        v = pixel[n] // hw
        k0, k1, k2 = faces[face[n], 0], faces[face[n], 1], faces[face[n], 2]
        b0, b1, b2 = bary[n, 0], bary[n, 1], bary[n, 2]
        tn = v if normals.shape[0] > 1 else 0
        x = _lerp(normals, tn, k0, k1, k2, b0, b1, b2, 0)
        y = _lerp(normals, tn, k0, k1, k2, b0, b1, b2, 1)
        z = _lerp(normals, tn, k0, k1, k2, b0, b1, b2, 2)
        m = max(math.sqrt(x * x + y * y + z * z), eps)
        nx, ny, nz = x / m, y / m, z / m
        out_normal[n, 0], out_normal[n, 1], out_normal[n, 2] = nx, ny, nz
        if colors.shape[0] > 0:
            tc = v if colors.shape[0] > 1 else 0
            ar = _lerp(colors, tc, k0, k1, k2, b0, b1, b2, 0)
            ag = _lerp(colors, tc, k0, k1, k2, b0, b1, b2, 1)
            ab = _lerp(colors, tc, k0, k1, k2, b0, b1, b2, 2)
        elif albedo.shape[0] > 0:
            ar, ag, ab = albedo[n, 0], albedo[n, 1], albedo[n, 2]
        else:
            ar = ag = ab = gray
        if mode == 0:
            out_color[n, 0], out_color[n, 1], out_color[n, 2] = ar, ag, ab
        elif mode == 2:
            out_color[n, 0], out_color[n, 1] = nx * half + half, ny * half + half
            out_color[n, 2] = nz * half + half
        else:
            s = _facing(n, v, k0, k1, k2, bary, points, eye, nx, ny, nz)
            tl = v if light.shape[0] > 1 else 0
            d = s * (nx * light[tl, 0] + ny * light[tl, 1] + nz * light[tl, 2])
            scale = ambient + (one - ambient) * max(d, zero)
            out_color[n, 0], out_color[n, 1], out_color[n, 2] = ar * scale, ag * scale, ab * scale


@njit(cache=True)
def _facing(n, v, k0, k1, k2, bary, points, eye, nx, ny, nz):
    """+1, or −1 where the unit normal (nx, ny, nz) of fragment n points away from the eye."""
    b0, b1, b2 = bary[n, 0], bary[n, 1], bary[n, 2]
    tp = v if points.shape[0] > 1 else 0
    ex = eye[v, 0] - _lerp(points, tp, k0, k1, k2, b0, b1, b2, 0)
    ey = eye[v, 1] - _lerp(points, tp, k0, k1, k2, b0, b1, b2, 1)
    ez = eye[v, 2] - _lerp(points, tp, k0, k1, k2, b0, b1, b2, 2)
    return bary.dtype.type(-1.0 if nx * ex + ny * ey + nz * ez < 0 else 1.0)


@njit(cache=True)
def _shade_backward(
    bary,
    faces,
    face,
    pixel,
    hw,
    normals,
    colors,
    albedo,
    points,
    eye,
    light,
    consts,
    grad_color,
    grad_normal,
    grad_bary,
    grad_normals,
    grad_colors,
    grad_albedo,
    grad_light,
):
    """Gradients of :func:`_shade_forward` for grad_color (N,3) and grad_normal (N,3) (0 rows:
    zero): grad_bary (N,3)
    and grad_albedo (N,3) written, grad_normals, grad_colors (like their inputs) and
    grad_light (like light) accumulated into; any of the last four may have 0 rows."""
    mode, ambient = int(consts[0]), consts[2]
    dt = bary.dtype.type
    eps = dt(1e-20)
    want_n, want_c = grad_normals.shape[0] > 0, grad_colors.shape[0] > 0
    want_a, want_l = grad_albedo.shape[0] > 0, grad_light.shape[0] > 0
    for n in range(bary.shape[0]):
        v = pixel[n] // hw
        k0, k1, k2 = faces[face[n], 0], faces[face[n], 1], faces[face[n], 2]
        b = (bary[n, 0], bary[n, 1], bary[n, 2])
        rn = v if normals.shape[0] > 1 else 0
        x = _lerp(normals, rn, k0, k1, k2, b[0], b[1], b[2], 0)
        y = _lerp(normals, rn, k0, k1, k2, b[0], b[1], b[2], 1)
        z = _lerp(normals, rn, k0, k1, k2, b[0], b[1], b[2], 2)
        length = math.sqrt(x * x + y * y + z * z)
        m = max(length, eps)
        nx, ny, nz = x / m, y / m, z / m
        if grad_normal.shape[0] > 0:
            gnx, gny, gnz = grad_normal[n, 0], grad_normal[n, 1], grad_normal[n, 2]
        else:
            gnx = gny = gnz = dt(0.0)
        ga = (dt(0.0), dt(0.0), dt(0.0))
        if mode == 0:
            ga = (grad_color[n, 0], grad_color[n, 1], grad_color[n, 2])
        elif mode == 2:
            gnx += dt(0.5) * grad_color[n, 0]
            gny += dt(0.5) * grad_color[n, 1]
            gnz += dt(0.5) * grad_color[n, 2]
        else:
            if colors.shape[0] > 0:
                rc = v if colors.shape[0] > 1 else 0
                a = (
                    _lerp(colors, rc, k0, k1, k2, b[0], b[1], b[2], 0),
                    _lerp(colors, rc, k0, k1, k2, b[0], b[1], b[2], 1),
                    _lerp(colors, rc, k0, k1, k2, b[0], b[1], b[2], 2),
                )
            elif albedo.shape[0] > 0:
                a = (albedo[n, 0], albedo[n, 1], albedo[n, 2])
            else:
                a = (consts[1], consts[1], consts[1])
            s = _facing(n, v, k0, k1, k2, bary, points, eye, nx, ny, nz)
            rl = v if light.shape[0] > 1 else 0
            lx, ly, lz = light[rl, 0], light[rl, 1], light[rl, 2]
            d = s * (nx * lx + ny * ly + nz * lz)
            scale = ambient + (dt(1.0) - ambient) * max(d, dt(0.0))
            gc = (grad_color[n, 0], grad_color[n, 1], grad_color[n, 2])
            ga = (gc[0] * scale, gc[1] * scale, gc[2] * scale)
            if d >= 0:  # clamp_min passes the gradient at its bound, as PyTorch's
                g_d = (gc[0] * a[0] + gc[1] * a[1] + gc[2] * a[2]) * (dt(1.0) - ambient) * s
                gnx += g_d * lx
                gny += g_d * ly
                gnz += g_d * lz
                if want_l:
                    grad_light[rl, 0] += g_d * nx
                    grad_light[rl, 1] += g_d * ny
                    grad_light[rl, 2] += g_d * nz
        # n = x / max(|x|, eps)
        if length >= eps:
            dot = nx * gnx + ny * gny + nz * gnz
            gx, gy, gz = (gnx - nx * dot) / m, (gny - ny * dot) / m, (gnz - nz * dot) / m
        else:
            gx, gy, gz = gnx / m, gny / m, gnz / m
        if want_a:
            grad_albedo[n, 0], grad_albedo[n, 1], grad_albedo[n, 2] = ga[0], ga[1], ga[2]
        rc = v if colors.shape[0] > 1 else 0
        for k in range(3):
            row = k0 if k == 0 else (k1 if k == 1 else k2)
            acc = normals[rn, row, 0] * gx + normals[rn, row, 1] * gy + normals[rn, row, 2] * gz
            if want_n:
                grad_normals[rn, row, 0] += b[k] * gx
                grad_normals[rn, row, 1] += b[k] * gy
                grad_normals[rn, row, 2] += b[k] * gz
            if colors.shape[0] > 0:
                acc += colors[rc, row, 0] * ga[0] + colors[rc, row, 1] * ga[1]
                acc += colors[rc, row, 2] * ga[2]
                if want_c:
                    grad_colors[rc, row, 0] += b[k] * ga[0]
                    grad_colors[rc, row, 1] += b[k] * ga[1]
                    grad_colors[rc, row, 2] += b[k] * ga[2]
            grad_bary[n, k] = acc


class Shade(torch.autograd.Function):
    """Interpolation of normals and albedo, normalization and shading of fragments in one
    compiled pass (CPU), as the facade's PyTorch path computes them.

    ``Shade.apply(bary, normals, colors, albedo, points, light, faces, face, pixel, eye,
    consts, hw)`` with bary (N,3), normals (B|1,V,3), colors (B|1,V,3) or (0,V,3), albedo
    (N,3) or (0,3), light (B|1,3) (autograd on these five), points (B|1,V,3) and eye (B,3)
    (only for the facing test: no gradient), faces (F,3), face and pixel (N,) long, consts
    (3,) float64: mode, gray, ambient, and hw the pixels per view (see
    :func:`_shade_forward`) → color (N,3), unit normal (N,3).
    """

    @staticmethod
    def forward(
        ctx, bary, normals, colors, albedo, points, light, faces, face, pixel, eye, consts, hw
    ):
        dt = bary.dtype
        tables = [
            t.detach().contiguous().to(dt)
            for t in (bary, normals, colors, albedo, points, eye, light, consts)
        ]
        index = [t.contiguous() for t in (faces, face, pixel)]
        color = bary.new_empty((bary.shape[0], 3))
        normal = bary.new_empty((bary.shape[0], 3))
        arrays = [t.numpy() for t in tables]
        _shade_forward(
            arrays[0],
            *(t.numpy() for t in index),
            hw,
            *arrays[1:],
            color.numpy(),
            normal.numpy(),
        )
        ctx.save_for_backward(*tables, *index)
        ctx.hw = hw
        return color, normal

    @staticmethod
    def backward(ctx, grad_color, grad_normal):
        bary, *tables, faces, face, pixel = ctx.saved_tensors
        normals, colors, albedo, light = tables[0], tables[1], tables[2], tables[5]
        dt = bary.dtype
        g_c = torch.zeros_like(bary) if grad_color is None else grad_color.contiguous().to(dt)
        # no normal image gradient: 0 rows, not a zero-filled (N,3)
        g_n = bary.new_empty((0, 3)) if grad_normal is None else grad_normal.contiguous().to(dt)
        need = ctx.needs_input_grad
        grad_bary = torch.empty_like(bary)
        grads = [
            torch.zeros_like(t) if need[i] else t.new_empty((0, *t.shape[1:]))
            for i, t in ((1, normals), (2, colors), (3, albedo), (5, light))
        ]
        _shade_backward(
            bary.numpy(),
            faces.numpy(),
            face.numpy(),
            pixel.numpy(),
            ctx.hw,
            *(t.numpy() for t in tables),
            g_c.numpy(),
            g_n.numpy(),
            grad_bary.numpy(),
            *(g.numpy() for g in grads),
        )
        out = [g if need[i] else None for i, g in zip((1, 2, 3, 5), grads, strict=True)]
        return grad_bary, out[0], out[1], out[2], None, out[3], *([None] * 6)


@njit(cache=True)
def _geometry_forward(normal, depth, pixel, out):
    """out (P,4), zero-filled: the normals (N,3) and depths (N,) of fragments at pixel (N,)."""
    for n in range(pixel.shape[0]):
        p = pixel[n]
        out[p, 0], out[p, 1], out[p, 2] = normal[n, 0], normal[n, 1], normal[n, 2]
        out[p, 3] = depth[n]


@njit(cache=True)
def _geometry_backward(pixel, grad_out, grad_normal, grad_depth):
    """Gradients of :func:`_geometry_forward`: the rows of grad_out (P,4) at the fragments."""
    for n in range(pixel.shape[0]):
        p = pixel[n]
        grad_normal[n, 0], grad_normal[n, 1] = grad_out[p, 0], grad_out[p, 1]
        grad_normal[n, 2], grad_depth[n] = grad_out[p, 2], grad_out[p, 3]


class GeometryImage(torch.autograd.Function):
    """Dense normal and depth images of fragments in one pass (CPU).

    ``GeometryImage.apply(normal, depth, pixel, shape)`` with normal (N,3), depth (N,),
    pixel (N,) long flat pixel indices, shape (B, H, W) → (B,H,W,4): normal, then depth,
    0 where no fragment is. Differentiable w.r.t. normal and depth.
    """

    @staticmethod
    def forward(ctx, normal: Tensor, depth: Tensor, pixel: Tensor, shape: tuple[int, int, int]):
        n = normal.detach().contiguous()
        out = n.new_zeros((shape[0] * shape[1] * shape[2], 4))
        _geometry_forward(
            n.numpy(), depth.detach().contiguous().to(n.dtype).numpy(), pixel.numpy(), out.numpy()
        )
        ctx.save_for_backward(pixel)
        ctx.shape = shape
        return out.reshape(*shape, 4)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        (pixel,) = ctx.saved_tensors
        g = grad_out.reshape(-1, 4).contiguous()
        grad_normal = g.new_empty((pixel.shape[0], 3))
        grad_depth = g.new_empty(pixel.shape[0])
        _geometry_backward(pixel.numpy(), g.numpy(), grad_normal.numpy(), grad_depth.numpy())
        return grad_normal, grad_depth, None, None
