"""The facade's whole render pass on CPU as two compiled kernels (numba): :class:`RenderPass`.

The fragment path (:func:`.rasterizer.rasterize`, then shading, compositing and
:func:`.rasterizer.antialias`, each a kernel of :mod:`.cpu_kernels` with its own
full-image inputs and outputs) stores every covered pixel's face, barycentrics and
color in arrays of all B views, and writes and reads whole images between the steps.
Here one forward kernel walks view by view and band by band (``ROWS_PER_BAND`` rows):

1. z-buffer of the band (:func:`.cpu_kernels._raster_band`, the same coverage and depth
   rules, so the same face ids bit for bit);
2. per pixel of the band: barycentrics, interpolation and shading of the visible face
   (:func:`.cpu_kernels._bary_at`, :func:`.cpu_kernels._shade_color`), written straight into
   the (B,H,W,4) image with alpha, or the background where no face is;
3. per view: the silhouette pairs (:func:`.cpu_kernels._view_pairs`) and the analytic
   blend across them, in place.

What backward needs is the int32 face-id image, the blended pairs and the unblended colors
of their two pixels. The backward kernel recomputes each covered pixel's barycentrics and
shading from the face id and pushes the image gradient through shading and barycentrics
into the vertex tables in the same loop; the blend's gradient is routed the same way to the
pixels of each pair, and through the edge crossing to the projected silhouette vertices.
Images and gradients equal the fragment path's (to rounding: sums are taken in another
order), which the tests check against the PyTorch reference.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit

from textmesh4d.render.cpu_kernels import (
    ROWS_PER_BAND,
    _bary_at,
    _bary_backward_at,
    _bin_bands,
    _corner_scatter,
    _crossing,
    _edges_at,
    _face_orientation,
    _facing,
    _lerp3,
    _raster_band,
    _setup_face,
    _shade_color,
    _shade_grad,
    _unit,
    _view_pairs,
    column_centers,
)


@njit(cache=True)
def _project(hv):
    """(proj (B,V,2), cw (B,V)): vertices in pixels (X/w, Y/w; X, Y where w ≤ 0) and clip w."""
    n_views, n_verts = hv.shape[0], hv.shape[1]
    proj = np.empty((n_views, n_verts, 2), hv.dtype)
    cw = np.empty((n_views, n_verts), hv.dtype)
    for v in range(n_views):
        for i in range(n_verts):
            w = hv[v, i, 2]
            d = w if w > 0 else hv.dtype.type(1.0)
            proj[v, i, 0], proj[v, i, 1], cw[v, i] = hv[v, i, 0] / d, hv[v, i, 1] / d, w
    return proj, cw


@njit(cache=True)
def _render_forward(
    hv, faces, resolution, consts, normals, colors, points, eye, light, shade, background,
    topology, max_walk, antialias, image, face_id,
):  # fmt: skip
    """Render B views into image (B·H·W, 4) (rgb and alpha, antialiased) and face_id (B,H,W)
    int32 (−1 empty); returns the blended silhouette pairs (M,4) int64 (rows as
    :func:`.cpu_kernels._view_pairs`) and the unblended colors of their near and far
    pixels (M,2,4).

    hv (B,V,3) homogeneous pixel coordinates; faces, topology (F,3) int64; resolution (2,)
    int64 (H, W); consts (4,) near, far, 1/far, 1/near; normals, points (B|1,V,3); colors
    (B|1,V,3) vertex colors or (0,V,3) for the constant gray; eye (B,3); light (B|1,3);
    shade (3,) float64: mode, gray, ambient (:func:`.cpu_kernels._shade_color`); background
    (B,H,W,3); antialias: whether to blend silhouettes.
    """
    n_views, n_faces = hv.shape[0], faces.shape[0]
    h, w = resolution[0], resolution[1]
    dt = hv.dtype.type
    mode, gray, ambient = int(shade[0]), dt(shade[1]), dt(shade[2])
    n_bands = (h + ROWS_PER_BAND - 1) // ROWS_PER_BAND
    coef = np.empty((n_faces, 12), hv.dtype)
    span = np.empty((n_faces, 12), np.float64)
    boxes = np.empty((n_faces, 4), np.int64)
    valid = np.zeros(n_faces, np.bool_)
    xcol = column_centers(w, hv)
    best = np.empty((ROWS_PER_BAND, w), np.float32)
    fid = np.empty((ROWS_PER_BAND, w), np.int32)
    depth = np.empty((h, w), hv.dtype)  # the current view's depth, for the pairs' near side
    proj, cw = _project(hv)
    flat_proj = proj.reshape((-1, 2))
    orient = np.zeros(n_faces, hv.dtype)
    front = np.zeros(n_faces, np.bool_)
    pairs = np.empty((1024, 4), np.int64)
    n_pairs = 0
    pair_colors = np.empty((1024, 2, 4), image.dtype)
    half = dt(0.5)
    has_colors = colors.shape[0] > 0
    for v in range(n_views):
        tn, tc = min(v, normals.shape[0] - 1), min(v, colors.shape[0] - 1)
        tp, tl = min(v, points.shape[0] - 1), min(v, light.shape[0] - 1)
        lx, ly, lz = light[tl, 0], light[tl, 1], light[tl, 2]
        for f in range(n_faces):
            valid[f] = _setup_face(hv, faces, v, f, resolution, consts, f, coef, span, boxes)
        offsets, members = _bin_bands(boxes, valid, 0, n_faces, n_bands)
        for band in range(n_bands):
            _raster_band(band, offsets, members, 0, coef, span, boxes, h, consts, xcol, best, fid)
            row_lo = band * ROWS_PER_BAND
            for r in range(row_lo, min(row_lo + ROWS_PER_BAND, h)):
                for c in range(w):
                    f = fid[r - row_lo, c]
                    face_id[v, r, c] = f
                    p = (v * h + r) * w + c
                    if f < 0:
                        depth[r, c] = np.inf
                        image[p, 0], image[p, 1] = background[v, r, c, 0], background[v, r, c, 1]
                        image[p, 2], image[p, 3] = background[v, r, c, 2], 0.0
                        continue
                    a, b, k, _, _, x0, x1, x2, y0, y1, y2 = _edges_at(hv, faces, f, v, r, c)
                    b0, b1, b2, z = _bary_at(hv, v, a, b, k, x0, x1, x2, y0, y1, y2)
                    depth[r, c] = z
                    x, y, zn = _lerp3(normals, tn, a, b, k, b0, b1, b2)
                    nx, ny, nz, _, _ = _unit(x, y, zn)
                    ar = ag = ab = gray
                    if has_colors:
                        ar, ag, ab = _lerp3(colors, tc, a, b, k, b0, b1, b2)
                    s = _facing(tp, v, a, b, k, b0, b1, b2, points, eye, nx, ny, nz)
                    cr, cg, cb = _shade_color(mode, ambient, nx, ny, nz, s, lx, ly, lz, ar, ag, ab)
                    image[p, 0], image[p, 1], image[p, 2], image[p, 3] = cr, cg, cb, 1.0
        if not antialias:
            continue
        _face_orientation(proj, cw, v, faces, orient, front)
        start = n_pairs
        pairs, n_pairs = _view_pairs(
            v, face_id[v], depth, proj, faces, topology, orient, front, max_walk, pairs, n_pairs
        )
        if pair_colors.shape[0] < pairs.shape[0]:
            grown = np.empty((pairs.shape[0], 2, 4), image.dtype)
            grown[:start] = pair_colors[:start]
            pair_colors = grown
        for m in range(start, n_pairs):  # the unblended colors, before any blend is added
            for ch in range(4):
                pair_colors[m, 0, ch] = image[pairs[m, 0], ch]
                pair_colors[m, 1, ch] = image[pairs[m, 1], ch]
        for m in range(start, n_pairs):
            t = _crossing(flat_proj, pairs, m, w, h * w)[0]
            # the far pixel gains (t − ½) of the near color, else the near one (½ − t) of the far
            if t > half:
                for ch in range(4):
                    image[pairs[m, 1], ch] += (t - half) * (
                        pair_colors[m, 0, ch] - pair_colors[m, 1, ch]
                    )
            else:
                for ch in range(4):
                    image[pairs[m, 0], ch] += (half - t) * (
                        pair_colors[m, 1, ch] - pair_colors[m, 0, ch]
                    )
    return pairs[:n_pairs].copy(), pair_colors[:n_pairs].copy()


@njit(cache=True, inline="always")
def _project_backward(hv, row, gx, gy, grad_hv):
    """Accumulate into grad_hv the gradient (gx, gy) of vertex row (v·V + i)'s projection."""
    n_verts = hv.shape[1]
    v = row // n_verts
    i = row - v * n_verts
    w = hv[v, i, 2]
    if w > 0:
        grad_hv[v, i, 0] += gx / w
        grad_hv[v, i, 1] += gy / w
        grad_hv[v, i, 2] += -(gx * hv[v, i, 0] + gy * hv[v, i, 1]) / (w * w)
    else:
        grad_hv[v, i, 0] += gx
        grad_hv[v, i, 1] += gy


@njit(cache=True)
def _render_backward(
    hv, faces, resolution, normals, colors, points, eye, light, shade, face_id, pairs,
    pair_colors, grad_image, grad_hv, grad_normals, grad_colors, grad_light, grad_background,
):  # fmt: skip
    """Gradients of :func:`_render_forward` for grad_image (B·H·W, 4): accumulated into
    grad_hv (B,V,3), grad_normals, grad_colors (like their tables; any (·,V,3) table when
    colors has no rows) and grad_light (like light); grad_background (B·H·W, 3) written
    unless it has 0 rows."""
    n_views = hv.shape[0]
    h, w = resolution[0], resolution[1]
    hw = h * w
    dt = hv.dtype.type
    mode, gray, ambient = int(shade[0]), dt(shade[1]), dt(shade[2])
    half, zero = dt(0.5), dt(0.0)
    want_bg = grad_background.shape[0] > 0
    has_colors = colors.shape[0] > 0
    proj, _ = _project(hv)
    flat_proj = proj.reshape((-1, 2))
    # silhouettes first: the blend's gradient w.r.t. the edge ends, and w.r.t. the
    # unblended colors of the near and the far pixel of each pair, merged below in pixel order
    n_pairs = pairs.shape[0]
    corr_pixel = np.empty(2 * n_pairs, np.int64)
    corr = np.empty((2 * n_pairs, 3), hv.dtype)
    for m in range(n_pairs):
        t, raw, e_i, e_o, cix, ciy, cox, coy, vax, vay, dx, dy = _crossing(
            flat_proj, pairs, m, w, hw
        )
        g_t = zero
        corr_pixel[2 * m], corr_pixel[2 * m + 1] = pairs[m, 0], pairs[m, 1]
        if t > half:
            for ch in range(4):
                g = grad_image[pairs[m, 1], ch]
                g_t += g * (pair_colors[m, 0, ch] - pair_colors[m, 1, ch])
                if ch < 3:
                    corr[2 * m, ch], corr[2 * m + 1, ch] = (t - half) * g, -(t - half) * g
        else:
            for ch in range(4):
                g = grad_image[pairs[m, 0], ch]
                g_t -= g * (pair_colors[m, 1, ch] - pair_colors[m, 0, ch])
                if ch < 3:
                    corr[2 * m + 1, ch], corr[2 * m, ch] = (half - t) * g, -(half - t) * g
        if not (raw >= zero and raw <= dt(1.0)):
            continue  # clamped: t does not move with the edge
        # t = e_i / (e_i − e_o), e = d × (c − v_a) with d = v_b − v_a
        den = e_i - e_o
        g_ei = g_t * -e_o / (den * den)
        g_eo = g_t * e_i / (den * den)
        g_dx = g_ei * (ciy - vay) + g_eo * (coy - vay)
        g_dy = -(g_ei * (cix - vax) + g_eo * (cox - vax))
        g_vax = (g_ei + g_eo) * dy
        g_vay = -(g_ei + g_eo) * dx
        _project_backward(hv, pairs[m, 2], g_vax - g_dx, g_vay - g_dy, grad_hv)
        _project_backward(hv, pairs[m, 3], g_dx, g_dy, grad_hv)
    order = np.argsort(corr_pixel, kind="mergesort")
    next_corr = 0
    for v in range(n_views):
        tn, tc = min(v, normals.shape[0] - 1), min(v, colors.shape[0] - 1)
        tp, tl = min(v, points.shape[0] - 1), min(v, light.shape[0] - 1)
        lx, ly, lz = light[tl, 0], light[tl, 1], light[tl, 2]
        for r in range(h):
            for c in range(w):
                p = (v * h + r) * w + c
                g0, g1, g2 = grad_image[p, 0], grad_image[p, 1], grad_image[p, 2]
                while next_corr < order.shape[0] and corr_pixel[order[next_corr]] == p:
                    q = order[next_corr]
                    g0, g1, g2 = g0 + corr[q, 0], g1 + corr[q, 1], g2 + corr[q, 2]
                    next_corr += 1
                f = face_id[v, r, c]
                if f < 0:
                    if want_bg:
                        grad_background[p, 0], grad_background[p, 1] = g0, g1
                        grad_background[p, 2] = g2
                    continue
                # the unblended color's gradient through shading and barycentrics
                a, b, k, pr, pc, x0, x1, x2, y0, y1, y2 = _edges_at(hv, faces, f, v, r, c)
                b0, b1, b2, _ = _bary_at(hv, v, a, b, k, x0, x1, x2, y0, y1, y2)
                x, y, z = _lerp3(normals, tn, a, b, k, b0, b1, b2)
                nx, ny, nz, length_m, length = _unit(x, y, z)
                ar = ag = ab = gray
                if has_colors:
                    ar, ag, ab = _lerp3(colors, tc, a, b, k, b0, b1, b2)
                s = _facing(tp, v, a, b, k, b0, b1, b2, points, eye, nx, ny, nz)
                gx, gy, gz, ga0, ga1, ga2, g_d = _shade_grad(
                    mode, ambient, nx, ny, nz, length_m, length, s, lx, ly, lz, ar, ag, ab,
                    g0, g1, g2, zero, zero, zero,
                )  # fmt: skip
                gb0 = _corner_scatter(normals, grad_normals, tn, a, b0, gx, gy, gz)
                gb1 = _corner_scatter(normals, grad_normals, tn, b, b1, gx, gy, gz)
                gb2 = _corner_scatter(normals, grad_normals, tn, k, b2, gx, gy, gz)
                if has_colors:
                    gb0 += _corner_scatter(colors, grad_colors, tc, a, b0, ga0, ga1, ga2)
                    gb1 += _corner_scatter(colors, grad_colors, tc, b, b1, ga0, ga1, ga2)
                    gb2 += _corner_scatter(colors, grad_colors, tc, k, b2, ga0, ga1, ga2)
                grad_light[tl, 0] += g_d * nx
                grad_light[tl, 1] += g_d * ny
                grad_light[tl, 2] += g_d * nz
                _bary_backward_at(
                    hv, v, a, b, k, pr, pc, x0, x1, x2, y0, y1, y2, b0, b1, b2, gb0, gb1, gb2,
                    zero, grad_hv,
                )  # fmt: skip


class RenderPass(torch.autograd.Function):
    """Rasterize, shade, composite and antialias B views in one compiled pass (CPU).

    ``RenderPass.apply(hv, normals, colors, light, background, faces, topology, points, eye,
    consts, shade, resolution, antialias, max_walk)`` with hv (B,V,3) homogeneous pixel
    coordinates, normals (B|1,V,3), colors (B|1,V,3) vertex colors or (0,V,3) for the
    constant gray, light (B|1,3) unit directions toward the light, background (B,H,W,3)
    (may be broadcast) — autograd on these five —, faces and topology (F,3) long, points
    (B|1,V,3) and eye (B,3) (the facing test), consts (4,) near, far, 1/far, 1/near,
    shade (3,) float64 mode, gray, ambient, resolution (H, W), antialias, max_walk →
    image (B,H,W,4) rgb and alpha, face_id (B,H,W) int32 (not differentiable).
    """

    @staticmethod
    def forward(
        ctx, hv, normals, colors, light, background, faces, topology, points, eye, consts,
        shade, resolution, antialias, max_walk,
    ):  # fmt: skip
        dt = hv.dtype
        b, n_verts = hv.shape[:2]
        h, w = resolution
        tables = [t.detach().contiguous().to(dt) for t in (hv, normals, colors, points, eye, light)]
        hv_d, normals_d, colors_d, points_d, eye_d, light_d = tables
        index = [t.contiguous() for t in (faces, topology)]
        image = hv_d.new_empty((b * h * w, 4))
        face_id = torch.empty((b, h, w), dtype=torch.int32)
        res = np.array([h, w], dtype=np.int64)
        pairs, pair_colors = _render_forward(
            hv_d.numpy(),
            index[0].numpy(),
            res,
            consts.numpy(),
            normals_d.numpy(),
            colors_d.numpy(),
            points_d.numpy(),
            eye_d.numpy(),
            light_d.numpy(),
            shade.numpy(),
            background.detach().to(dt).numpy(),
            index[1].numpy(),
            max_walk,
            antialias,
            image.numpy(),
            face_id.numpy(),
        )
        ctx.save_for_backward(
            *tables, index[0], face_id, torch.from_numpy(pairs), torch.from_numpy(pair_colors)
        )
        ctx.shade, ctx.resolution = shade, res
        ctx.mark_non_differentiable(face_id)
        return image.reshape(b, h, w, 4), face_id

    @staticmethod
    def backward(ctx, grad_image, _grad_face_id):
        hv, normals, colors, points, eye, light, faces, face_id, pairs, pair_colors = (
            ctx.saved_tensors
        )
        need = ctx.needs_input_grad
        g = grad_image.reshape(-1, 4).contiguous().to(hv.dtype)
        grad_hv = torch.zeros_like(hv)
        # every table gets a gradient table (dropped when not wanted): no branch per pixel
        grads = [torch.zeros_like(t) for t in (normals, colors, light)]
        grad_bg = g.new_zeros((g.shape[0], 3) if need[4] else (0, 3))
        _render_backward(
            hv.numpy(),
            faces.numpy(),
            ctx.resolution,
            normals.numpy(),
            colors.numpy(),
            points.numpy(),
            eye.numpy(),
            light.numpy(),
            ctx.shade.numpy(),
            face_id.numpy(),
            pairs.numpy(),
            pair_colors.numpy(),
            g.numpy(),
            grad_hv.numpy(),
            *(t.numpy() for t in grads),
            grad_bg.numpy(),
        )
        out = [t if need[i] else None for i, t in zip((1, 2, 3), grads, strict=True)]
        bg = grad_bg.reshape(*face_id.shape, 3) if need[4] else None
        return grad_hv, out[0], out[1], out[2], bg, *([None] * 9)
