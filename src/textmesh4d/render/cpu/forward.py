"""The one-pass render's forward kernel (compiled CPU path): :class:`.functions.RenderPass`.

Reads the homogeneous pixel coordinates hv (B,V,3), the faces and their edge topology, the
vertex normals and points, the colors or texels with their uvs and mip levels, the light,
eye and background; writes, for a range of views (threads take disjoint ranges), the
(B,H,W,3) rgb and (B,H,W,1) alpha images, the int32 face-id images, and the blended
silhouette pairs with the unblended colors of their two pixels (what the backward of
:mod:`.backward` needs). One kernel walks view by view and band by band
(:data:`.common.ROWS_PER_BAND` rows):

1. z-buffer of the band (:func:`.depth._raster_band`, the same coverage and depth rules, so
   the same face ids bit for bit);
2. the band's shading (:func:`_shade_band`), run by run (the pixels of a row showing one
   face: :func:`_row_stretches`, :func:`_run_start`, :func:`_plane3`),
   :data:`.common.SHADE_LANES` pixels at a time (:func:`_run_pixel`, :func:`_lane_color`),
   written straight into the images, or the background where no face is;
3. the silhouette pairs of the band above (:mod:`.antialias`), found while its face ids and
   depths (a ring of :data:`.common.DEPTH_RING_ROWS` rows) are in the cache, and blended
   one band later, in place (:func:`_blend_pairs`).

The fragment path (``rasterizer.rasterize``, then shading, compositing and
``antialias.antialias``, each a kernel with its own full-image inputs and outputs) stores
every covered pixel's face, barycentrics and color for all B views; this kernel keeps no
fragment arrays and no intermediate images. Its images equal the fragment path's (to
rounding), which the tests check against the PyTorch reference.

Rules of docs/rendering.md it follows ("The one-pass render"; "Rules the kernels follow"):
IEEE division (``error_model="numpy"``) instead of a zero check per division, as degenerate
faces never reach the per-pixel code; the shading kernel :func:`_shade_band` may fuse
multiply-adds (fastmath ``contract``) and so calls only inlined helpers (numba builds a
called function with its caller's fastmath flags and keeps that build, and a z-buffer or
antialias kernel built that way would round differently from the PyTorch path); unsigned
indices in the copy of a chunk into the images; fixed-size chunks into a local buffer; the
work arrays small or made once per call (fresh pages cost a fault each).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .antialias import _crossing, _face_orientation, _mark_silhouettes, _pair_mask, _pair_rows
from .common import DEPTH_RING_MASK, DEPTH_RING_ROWS, ROWS_PER_BAND, SHADE_LANES
from .depth import _raster_band, _zbuffer_workspace
from .fragments import _edges_at
from .setup import _setup_view
from .shading import (
    _bilinear,
    _mip_choice,
    _run_uv_planes,
    _shade_color,
    _texel_footprint,
    _trilinear,
    _unit,
    _uv_step,
)


@njit(cache=True, inline="always")
def _texture_views(texels, levels):
    """Number of texture views in texels (R,3) with levels (L,3) (1 when there is no texture)."""
    total = 0
    for lv in range(levels.shape[0]):
        total += levels[lv, 1] * levels[lv, 2]
    return max(texels.shape[0] // max(total, 1), 1)


@njit(cache=True, inline="always")
def _pixel(hv, i):
    """Row i of homogeneous pixel coordinates hv (N,3) in pixels: (X/w, Y/w), or (X, Y)
    where w ≤ 0."""
    w = hv[i, 2]
    d = w if w > 0 else hv.dtype.type(1.0)
    return hv[i, 0] / d, hv[i, 1] / d


@njit(cache=True, inline="always")
def _project_view(hv, v, proj, cw):
    """Fill proj (V,2) with view v's vertices of hv (B,V,3) in pixels (:func:`_pixel`) and
    cw (V,) with their clip w."""
    view = hv[v]
    for i in range(view.shape[0]):
        proj[i, 0], proj[i, 1] = _pixel(view, i)
        cw[i] = view[i, 2]


@njit(cache=True, inline="always")
def _run_start(hv, faces, f, v, r, c):
    """Set-up of a run: the pixels of row r from column c on that show face f of view v.

    Returns the corners a, b, k, the center (pr, pc) of the run's first pixel, the corners'
    homogeneous coordinates shifted to that center (x_i, y_i, as :func:`_edges_at`), the edge
    functions there ``d_i = x_j·y_k − y_j·x_k`` (as :func:`_bary_at`), their step per pixel to
    the right ``q_i = ∂d_i/∂c = y_j·w_k − w_j·y_k`` (y_i is the same along a row) and the
    corners' clip w. At step t of the run the edge functions are ``d_i + t·q_i``: within a row
    they are linear in the column.
    """
    a, b, k, pr, pc, x0, x1, x2, y0, y1, y2 = _edges_at(hv, faces, f, v, r, c)
    wa, wb, wk = hv[v, a, 2], hv[v, b, 2], hv[v, k, 2]
    return (
        a, b, k, pr, pc, x0, x1, x2, y0, y1, y2,
        x1 * y2 - y1 * x2, x2 * y0 - y2 * x0, x0 * y1 - y0 * x1,
        y1 * wk - wb * y2, y2 * wa - wk * y0, y0 * wb - wa * y1,
        wa, wb, wk,
    )  # fmt: skip


@njit(cache=True, inline="always")
def _plane(table, t, a, b, k, d0, d1, d2, q0, q1, q2, ch):
    """(Σ d_i·A_i, Σ q_i·A_i) for channel ch of table (B|1,V,3) row t at the corners a, b, k:
    the barycentric numerator of the attribute at a run's first pixel and its step per
    pixel (the attribute at step t is ``(P_0 + t·P_1) / Σ(d_i + t·q_i)``)."""
    ta, tb, tk = table[t, a, ch], table[t, b, ch], table[t, k, ch]
    return d0 * ta + d1 * tb + d2 * tk, q0 * ta + q1 * tb + q2 * tk


@njit(cache=True, inline="always")
def _plane3(table, t, a, b, k, d0, d1, d2, q0, q1, q2):
    """The three channels' :func:`_plane` pairs, channel-major (6)."""
    return (
        _plane(table, t, a, b, k, d0, d1, d2, q0, q1, q2, 0)
        + _plane(table, t, a, b, k, d0, d1, d2, q0, q1, q2, 1)
        + _plane(table, t, a, b, k, d0, d1, d2, q0, q1, q2, 2)
    )


@njit(cache=True, inline="always")
def _run_planes(normals, points, albedo, tn, tp, ta, a, b, k, d0, d1, d2, q0, q1, q2):
    """The :func:`_plane3` planes of a run's normal, point (the facing test) and albedo, from
    tables rows tn, tp, ta. Without branches (see the note above :func:`_lerp`): without
    vertex colors the caller passes any (·,V,3) table as albedo, whose plane is unused."""
    return (
        _plane3(normals, tn, a, b, k, d0, d1, d2, q0, q1, q2),
        _plane3(points, tp, a, b, k, d0, d1, d2, q0, q1, q2),
        _plane3(albedo, ta, a, b, k, d0, d1, d2, q0, q1, q2),
    )


@njit(cache=True, inline="always")
def _run_pixel(t, d0, d1, d2, q0, q1, q2, pn, pp, ex, ey, ez):
    """Step t of a run (:func:`_run_start`) with the normal and point planes pn, pp
    (:func:`_plane3`) and the eye (ex, ey, ez): (1/Σd, the barycentrics (3), the interpolated
    normal x (3), its unit n (3), max(|x|, eps), |x| (as :func:`_unit`), and −1 where n points
    away from the eye, else +1)."""
    e0, e1, e2 = d0 + t * q0, d1 + t * q1, d2 + t * q2
    inv = type(t)(1.0) / (e0 + e1 + e2)
    x, y, z = (pn[0] + t * pn[1]) * inv, (pn[2] + t * pn[3]) * inv, (pn[4] + t * pn[5]) * inv
    nx, ny, nz, m, length = _unit(x, y, z)
    px, py, pz = (pp[0] + t * pp[1]) * inv, (pp[2] + t * pp[3]) * inv, (pp[4] + t * pp[5]) * inv
    dot = nx * (ex - px) + ny * (ey - py) + nz * (ez - pz)
    sgn = type(t)(-1.0 if dot < 0 else 1.0)
    return inv, e0 * inv, e1 * inv, e2 * inv, x, y, z, nx, ny, nz, m, length, sgn


@njit(cache=True, inline="always")
def _row_stretches(ids, v, r, w, starts):
    """Split row r of view v of ids (B,H,W) into stretches of equal ids (runs of one face, or
    empty pixels): their first columns into starts (≥ W + 1,) int64, in order, then W after
    the last; returns their number.

    Without branches (each pixel's column is written at the count so far, which grows where
    the id changes): a scan that tested each pixel against its run's face would mispredict
    at every run's end.
    """
    n = np.uint64(0)
    prev = ids[v, r, 0] ^ np.int32(1)  # differs from the first id
    vv, rr = np.uint64(v), np.uint64(r)
    for c in range(np.uint64(w)):
        f = ids[vv, rr, c]
        starts[n] = c
        n += np.uint64(f != prev)
        prev = f
    starts[n] = w
    return n


@njit(cache=True, inline="always")
def _lane_color(mode, t, s0, s1, z0, z1, pn, pp, pa, has_colors, gray, ambient, light, eye):
    """(depth, r, g, b) at step t of a run, as :func:`_run_pixel` and :func:`_shade_color` give
    them (the albedo: the vertex colors' plane pa over Σd, or gray), with fewer operations:
    the run's planes pn, pp, pa (:func:`_plane3`), the sums' planes ``Σd_i + t·Σq_i = s0 + t·s1`` and
    ``Σ(d_i + t·q_i)·w_i = z0 + t·z1`` (depth = that over the first), light (lx, ly, lz),
    eye (ex, ey, ez). Called with a literal mode, so each caller's loop keeps only its mode.

    The normal's numerator X (the interpolated normal x = X/σ, σ = s0 + t·s1) needs no
    division: n = x / max(|x|, ε) = sign(σ)·X / max(|X|, ε·|σ|). Nor does the facing test:
    ``x·(eye − p) = (X·(σ·eye − P)) / σ²`` (P the point plane's numerator) has the sign of
    ``X·(σ·eye − P)``.
    """
    one = type(t)(1.0)
    sig = s0 + t * s1
    inv = one / sig
    depth = (z0 + t * z1) * inv
    if has_colors:
        ar, ag, ab = pa[0] + t * pa[1], pa[2] + t * pa[3], pa[4] + t * pa[5]
        k = inv
    else:
        ar, ag, ab, k = gray, gray, gray, one
    if mode == 0:
        return depth, ar * k, ag * k, ab * k
    xx, xy, xz = pn[0] + t * pn[1], pn[2] + t * pn[3], pn[4] + t * pn[5]
    m = max(math.sqrt(xx * xx + xy * xy + xz * xz), type(t)(1e-20) * abs(sig))
    if mode == 2:
        half = type(t)(0.5)
        f = (one if sig > 0 else -one) / m * half
        return depth, xx * f + half, xy * f + half, xz * f + half
    lx, ly, lz = light
    ex, ey, ez = eye
    px, py, pz = pp[0] + t * pp[1], pp[2] + t * pp[3], pp[4] + t * pp[5]
    dot = xx * (ex * sig - px) + xy * (ey * sig - py) + xz * (ez * sig - pz)
    # s·(n·l): s = −1 where n faces away from the eye, n·l = sign(σ)·(X·l)/m
    d = (xx * lx + xy * ly + xz * lz) / m
    d = -d if (dot < 0) != (sig < 0) else d
    scale = k * (ambient + (one - ambient) * max(d, type(t)(0.0)))
    return depth, ar * scale, ag * scale, ab * scale


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _shade_band(
    v, row_lo, fid, hv, faces, normals, colors, points, uvs, uv_faces, texels, levels,
    tex_size, background, tn, tc, tp, t_view, lx, ly, lz, ex, ey, ez, mode, gray, ambient,
    face_id, depth, rgb, alpha,
):  # fmt: skip
    """Shade the band of rows from row_lo of view v from its z-buffer fid (ROWS_PER_BAND,
    ≥ W) into face_id (B,H,W), depth (:data:`DEPTH_RING_ROWS`, W) (view depth, inf where
    empty; row r at r & DEPTH_RING_MASK), rgb (B·H·W,3) and alpha (B·H·W,) (tables as
    :func:`_render_forward`; tn, tc, tp, t_view their rows of view v; the light (lx, ly, lz)
    and eye (ex, ey, ez) of view v).

    Its own kernel so that it may fuse multiply-adds (fastmath "contract") while the z-buffer
    keeps the PyTorch path's rounding: it calls only inlined helpers (see the note above
    :func:`_texture_views`).
    """
    h, w = face_id.shape[1], face_id.shape[2]
    dt = hv.dtype.type
    buf = np.empty((4, SHADE_LANES), hv.dtype)  # depth and color of a chunk of a run
    n_levels, tex_w, tex_h = levels.shape[0], tex_size[0], tex_size[1]
    has_colors = colors.shape[0] > 0
    textured = uv_faces.shape[0] > 0 and not has_colors  # the albedo: colors, texture, gray
    albedo, ta = (colors, tc) if has_colors else (normals, tn)  # (see _run_planes)
    light, eye, far = (lx, ly, lz), (ex, ey, ez), dt(np.inf)
    # one background color per view (a broadcast (3,) color): no image reads
    const_bg = background.strides[1] == 0 and background.strides[2] == 0
    starts = np.empty(w + 1, np.int64)  # a row's stretches (:func:`_row_stretches`)
    band = fid.reshape((1,) + fid.shape)
    for r in range(row_lo, min(row_lo + ROWS_PER_BAND, h)):
        dr = np.uint64(r & DEPTH_RING_MASK)
        for i in range(_row_stretches(band, 0, r - row_lo, w, starts)):
            c, end = starts[i], starts[i + 1]
            f = fid[r - row_lo, c]
            if f < 0:  # a stretch of empty pixels: the background, one loop per image
                # unsigned indices: no wraparound selects, so the loops become vector stores
                lo, hi, row_px = np.uint64(c), np.uint64(end), np.uint64((v * h + r) * w)
                vv, rr = np.uint64(v), np.uint64(r)
                for cc in range(lo, hi):
                    face_id[vv, rr, cc] = -1
                for cc in range(lo, hi):
                    depth[dr, cc] = far
                for cc in range(lo, hi):
                    alpha[row_px + cc] = 0.0
                if const_bg:
                    g0, g1, g2 = (
                        background[v, r, 0, 0],
                        background[v, r, 0, 1],
                        background[v, r, 0, 2],
                    )
                    for cc in range(lo, hi):
                        p = row_px + cc
                        rgb[p, 0], rgb[p, 1], rgb[p, 2] = g0, g1, g2
                else:
                    for cc in range(lo, hi):
                        p = row_px + cc
                        rgb[p, 0], rgb[p, 1] = background[vv, rr, cc, 0], background[vv, rr, cc, 1]
                        rgb[p, 2] = background[vv, rr, cc, 2]
                continue
            # a run of pixels showing face f: attributes are linear along it in the
            # barycentric numerators, set up once per run
            a, b, k, _, _, x0, x1, x2, y0, y1, y2, d0, d1, d2, q0, q1, q2, wa, wb, wk = _run_start(
                hv, faces, f, v, r, c
            )
            pn, pp, pa = _run_planes(
                normals, points, albedo, tn, tp, ta, a, b, k, d0, d1, d2, q0, q1, q2
            )
            if textured:  # texture lookups (gathers, wrapping) stay one pixel at a time
                # the edge functions' steps per row (constant along the run)
                e0r, e1r, e2r = wb * x2 - wk * x1, wk * x0 - wa * x2, wa * x1 - wb * x0
                uvp = _run_uv_planes(uvs, uv_faces, f, d0, d1, d2, q0, q1, q2, e0r, e1r, e2r)
                sum_q, sum_r = q0 + q1 + q2, e0r + e1r + e2r
                for cc in range(c, end):
                    t = dt(cc - c)
                    inv, b0, b1, b2, _, _, _, nx, ny, nz, _, _, s = _run_pixel(
                        t, d0, d1, d2, q0, q1, q2, pn, pp, ex, ey, ez
                    )
                    face_id[v, r, cc] = f
                    depth[dr, cc] = b0 * wa + b1 * wb + b2 * wk
                    tu, tw, udc, vdc, udr, vdr = _uv_step(uvp, t, inv, sum_q, sum_r)
                    lo, hi, frac = _mip_choice(n_levels, tex_w, tex_h, udc, vdc, udr, vdr)
                    # the levels' records read here, not in a helper (see the note above
                    # :func:`_run_uv_planes`)
                    lh, lw = levels[lo, 1], levels[lo, 2]
                    fp_lo = _texel_footprint(levels[lo, 0] + t_view * lh * lw, lw, lh, tu, tw)
                    if frac > 0:  # between two levels
                        lh, lw = levels[hi, 1], levels[hi, 2]
                        fp_hi = _texel_footprint(levels[hi, 0] + t_view * lh * lw, lw, lh, tu, tw)
                        ar, ag, ab = _trilinear(texels, fp_lo, fp_hi, frac)
                    else:  # one level: magnified, or no mip levels (the same value)
                        ar, ag, ab = _bilinear(texels, fp_lo)
                    cr, cg, cb = _shade_color(mode, ambient, nx, ny, nz, s, lx, ly, lz, ar, ag, ab)
                    p = (v * h + r) * w + cc
                    rgb[p, 0], rgb[p, 1], rgb[p, 2], alpha[p] = cr, cg, cb, 1.0
                continue
            # SHADE_LANES pixels at a time, branch-free (vector instructions), into buf;
            # then the run's pixels are copied out. One loop per shading mode (a literal
            # mode in :func:`_lane_color`): each computes only what its mode needs.
            s0, s1 = d0 + d1 + d2, q0 + q1 + q2
            z0, z1 = d0 * wa + d1 * wb + d2 * wk, q0 * wa + q1 * wb + q2 * wk
            for start in range(c, end, SHADE_LANES):
                t0 = dt(start - c)
                if mode == 1:
                    for j in range(np.uint64(SHADE_LANES)):
                        buf[0, j], buf[1, j], buf[2, j], buf[3, j] = _lane_color(
                            1, t0 + dt(j), s0, s1, z0, z1, pn, pp, pa, has_colors, gray,
                            ambient, light, eye,
                        )  # fmt: skip
                elif mode == 0:
                    for j in range(np.uint64(SHADE_LANES)):
                        buf[0, j], buf[1, j], buf[2, j], buf[3, j] = _lane_color(
                            0, t0 + dt(j), s0, s1, z0, z1, pn, pp, pa, has_colors, gray,
                            ambient, light, eye,
                        )  # fmt: skip
                else:
                    for j in range(np.uint64(SHADE_LANES)):
                        buf[0, j], buf[1, j], buf[2, j], buf[3, j] = _lane_color(
                            2, t0 + dt(j), s0, s1, z0, z1, pn, pp, pa, has_colors, gray,
                            ambient, light, eye,
                        )  # fmt: skip
                # unsigned indices: no wraparound selects per pixel
                vv, rr, c_first = np.uint64(v), np.uint64(r), np.uint64(start)
                p_first = np.uint64((v * h + r) * w + start)
                for j in range(np.uint64(min(SHADE_LANES, end - start))):
                    cc, p = c_first + j, p_first + j
                    face_id[vv, rr, cc], depth[dr, cc] = f, buf[0, j]
                    rgb[p, 0], rgb[p, 1], rgb[p, 2], alpha[p] = buf[1, j], buf[2, j], buf[3, j], 1.0


@njit(cache=True, inline="always")
def _blend_pairs(proj, row0, pairs, pair_colors, lo, hi, w, h, rgb, alpha):
    """Blend the silhouette pairs lo to hi − 1 of one view into rgb (B·H·W,3) and alpha
    (B·H·W,) from their unblended colors pair_colors (M,2,4): the far pixel gains (t − ½) of
    the near color, else the near one (½ − t) of the far color (as :func:`antialias_apply`).
    proj (V,2): the view's projected vertices, whose rows are the pairs' vertex rows less row0."""
    half = proj.dtype.type(0.5)
    for m in range(lo, hi):
        t = _crossing(proj, pairs, m, w, h * w, row0)[0]
        if t > half:
            q, gain, src, dst = pairs[m, 1], t - half, 0, 1
        else:
            q, gain, src, dst = pairs[m, 0], half - t, 1, 0
        for ch in range(3):
            rgb[q, ch] += gain * (pair_colors[m, src, ch] - pair_colors[m, dst, ch])
        alpha[q] += gain * (pair_colors[m, src, 3] - pair_colors[m, dst, 3])


@njit(cache=True, error_model="numpy", nogil=True)
def _render_forward(
    hv, faces, resolution, consts, normals, colors, points, eye, light, shade, background,
    topology, max_walk, antialias, uvs, uv_faces, texels, levels, tex_size, rgb, alpha, face_id,
    v_lo, v_hi,
):  # fmt: skip
    """Render views v_lo to v_hi − 1 of B into rgb (B·H·W, 3) and alpha (B·H·W,)
    (antialiased) and face_id (B,H,W) int32 (−1 empty); returns their blended silhouette
    pairs (≥M,4) int64 (rows as :func:`.antialias._view_pairs`, view after view), the
    unblended colors of their near and far pixels (≥M,2,4) and M: the arrays' first M rows
    (the rest is unused capacity, not copied away). It writes only those views' images and
    runs without the GIL, so threads may render disjoint view ranges at once.

    hv (B,V,3) homogeneous pixel coordinates; faces, topology (F,3) int64; resolution (2,)
    int64 (H, W); consts (5,) near, far, 1/far, 1/near, cull; normals, points (B|1,V,3); colors
    (B|1,V,3) vertex colors or (0,V,3) for the constant gray; eye (B,3); light (B|1,3);
    shade (3,) float64: mode, gray, ambient (:func:`.shading._shade_color`); background
    (B,H,W,3); antialias: whether to blend silhouettes. A texture, when uv_faces (F,3) has
    rows, gives the albedo: uvs (T,2), texels (R,3) and levels (L,3) of
    ``texture_sampling.mip_levels`` with R/Σ level sizes views, tex_size (2,) level 0's (W, H).
    """
    n_faces = faces.shape[0]
    h, w = resolution[0], resolution[1]
    dt = hv.dtype.type
    mode, gray, ambient = int(shade[0]), dt(shade[1]), dt(shade[2])
    n_bands = (h + ROWS_PER_BAND - 1) // ROWS_PER_BAND
    n_verts = hv.shape[1]
    coef, span, boxes, valid, members, xcol, best, fid = _zbuffer_workspace(hv, n_faces, w)
    # the depth of the rows whose pairs are still to be found, for the pairs' near side: the
    # band shaded last and the one before (row r at r & DEPTH_RING_MASK)
    depth = np.empty((DEPTH_RING_ROWS, w), hv.dtype)
    proj, cw = np.empty((n_verts, 2), hv.dtype), np.empty(n_verts, hv.dtype)  # of view v
    orient = np.zeros(n_faces, hv.dtype)
    front = np.zeros(n_faces, np.bool_)
    # room for a convex outline's pairs (two per row and column) without growing: the pages
    # of unused rows are never touched
    capacity = (v_hi - v_lo) * 2 * (h + w) + 1024
    pairs = np.empty((capacity, 4), np.int64)
    n_pairs = 0
    mask = _pair_mask(h, w)
    pair_colors = np.empty((capacity, 2, 4), rgb.dtype)
    n_tex_views = _texture_views(texels, levels)
    for v in range(v_lo, v_hi):
        tn, tc = min(v, normals.shape[0] - 1), min(v, colors.shape[0] - 1)
        tp, tl = min(v, points.shape[0] - 1), min(v, light.shape[0] - 1)
        t_view = min(v, n_tex_views - 1)
        lx, ly, lz = light[tl, 0], light[tl, 1], light[tl, 2]
        ex, ey, ez = eye[v, 0], eye[v, 1], eye[v, 2]
        offsets, members = _setup_view(
            hv, faces, v, resolution, consts, coef, span, boxes, valid, members
        )
        if antialias:
            _project_view(hv, v, proj, cw)
            _face_orientation(proj, cw, faces, orient, front)
            _mark_silhouettes(proj, faces, topology, orient, front, mask, w)
        # the pairs of a band's rows are found once the band below is shaded, while its rows
        # are still in the cache; their unblended colors are taken at once, and they are
        # blended one band later, when no pair still to be found reads their pixels
        to_blend = n_pairs
        for band in range(n_bands + 1):
            row_lo = band * ROWS_PER_BAND
            if band < n_bands:
                _raster_band(band, offsets, members, coef, span, boxes, h, consts, xcol, best, fid)
                _shade_band(
                    v, row_lo, fid, hv, faces, normals, colors, points, uvs, uv_faces, texels,
                    levels, tex_size, background, tn, tc, tp, t_view, lx, ly, lz, ex, ey, ez,
                    mode, gray, ambient, face_id, depth, rgb, alpha,
                )  # fmt: skip
            if not antialias or band == 0:
                continue
            start = n_pairs
            pairs, n_pairs = _pair_rows(
                v, face_id[v], depth, DEPTH_RING_MASK, proj, faces, topology, orient, front,
                max_walk, pairs, n_pairs, mask, row_lo - ROWS_PER_BAND, min(row_lo, h),
            )  # fmt: skip
            if pair_colors.shape[0] < pairs.shape[0]:
                grown = np.empty((pairs.shape[0], 2, 4), rgb.dtype)
                grown[:start] = pair_colors[:start]
                pair_colors = grown
            for m in range(start, n_pairs):  # the unblended colors, before any blend is added
                for side in range(2):
                    q = pairs[m, side]
                    pair_colors[m, side, 0], pair_colors[m, side, 1] = rgb[q, 0], rgb[q, 1]
                    pair_colors[m, side, 2], pair_colors[m, side, 3] = rgb[q, 2], alpha[q]
            _blend_pairs(proj, v * n_verts, pairs, pair_colors, to_blend, start, w, h, rgb, alpha)
            to_blend = start
        if antialias:
            _blend_pairs(proj, v * n_verts, pairs, pair_colors, to_blend, n_pairs, w, h, rgb, alpha)
    return pairs, pair_colors, n_pairs
