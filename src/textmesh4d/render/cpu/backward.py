"""The one-pass render's backward kernel (compiled CPU path).

Reads what the forward kept (the int32 face-id images, the blended silhouette pairs and the
unblended colors of their two pixels), the image gradients of rgb and alpha, and the
forward's inputs (hv, normals, colors or texels, light, eye); writes the gradients w.r.t.
hv, the vertex normals, the colors or texels, the light and the background, for a range of
views (threads take disjoint ranges). Per view it first takes the blend's gradient (a
correction for each pixel of a pair, and the edge crossing's gradient to the projected
silhouette vertices), then the covered pixels face by face: the runs and corrections listed
in pixel order and grouped by face, each face's pixels gathered into flat buffers and their
shading recomputed in one branch-free loop (:func:`_lane_grad`), reduced to a few sums per
face (:func:`_face_sums`) that go to its corners once (:func:`_scatter_face_plane`,
:func:`_face_bary_backward`).

Rules of docs/rendering.md it follows ("The one-pass render"; "Rules the kernels follow"):
a loop that only reads flat 1-D buffers with unsigned indices and adds into scalars
vectorizes (fastmath ``contract`` and ``reassoc`` for its sums), so it calls only inlined
helpers; the image gradient of the run :data:`.common.RUNS_AHEAD` entries ahead and of the
pair :data:`.common.PAIRS_AHEAD` ahead is prefetched (``_prefetch``); per-face code is in
the loop body; IEEE division (``error_model="numpy"``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .antialias import _crossing_at, _crossing_grad
from .common import LANES, PAIRS_AHEAD, RUNS_AHEAD, _prefetch
from .forward import _pixel, _row_stretches, _run_pixel, _run_start, _texture_views
from .shading import (
    _bilinear,
    _bilinear_backward,
    _mip_choice,
    _run_uv_planes,
    _shade_grad,
    _shift_uv_planes,
    _texel_footprint,
    _trilinear,
    _trilinear_backward,
    _uv_step,
)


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


@njit(cache=True, inline="always")
def _face_plane(table, t, a, b, k, d, q, s, ch):
    """(Σ d_i·A_i, Σ q_i·A_i, Σ s_i·A_i) for channel ch of table (B|1,V,3) row t at the corners
    a, b, k: the barycentric numerator of the attribute at a face's reference pixel and its
    steps per column and per row, for the edge functions d (3) there and their steps q (3)
    per column and s (3) per row."""
    ta, tb, tk = table[t, a, ch], table[t, b, ch], table[t, k, ch]
    return (
        d[0] * ta + d[1] * tb + d[2] * tk,
        q[0] * ta + q[1] * tb + q[2] * tk,
        s[0] * ta + s[1] * tb + s[2] * tk,
    )


@njit(cache=True, inline="always")
def _face_plane3(table, t, a, b, k, d, q, s):
    """The three channels' :func:`_face_plane` triples, channel-major (9)."""
    return (
        _face_plane(table, t, a, b, k, d, q, s, 0)
        + _face_plane(table, t, a, b, k, d, q, s, 1)
        + _face_plane(table, t, a, b, k, d, q, s, 2)
    )


@njit(cache=True, inline="always")
def _shift_planes(pl, col, row):
    """The :func:`_plane3` pairs (numerator, step per column) of the :func:`_face_plane3`
    planes pl at the pixel col columns and row rows from the face's reference pixel (6)."""
    return (
        pl[0] + col * pl[1] + row * pl[2], pl[1],
        pl[3] + col * pl[4] + row * pl[5], pl[4],
        pl[6] + col * pl[7] + row * pl[8], pl[7],
    )  # fmt: skip


@njit(cache=True, inline="always")
def _lane_grad(mode, dc, dr, sp, pn, pp, pa, has_colors, gray, ambient, light, eye, g0, g1, g2):
    """The backward of a face's pixel Δc = dc, Δr = dr from its reference pixel, for the image
    gradient (g0, g1, g2): the forward's values again in :func:`_lane_color`'s form (with the
    face's planes, per column and per row), pushed back as :func:`_unit` and
    :func:`_shade_grad` would. Returns its shares of the face sums, already over s
    (:func:`_face_sums` with 1/s = 1) — the normal's (3), the albedo's (3), the mean's (1) —
    and its share of the light's gradient (3). sp: the plane (value,
    per column, per row) of s = Σ(d_i + Δc·q_i + Δr·s_i); pn, pp, pa: :func:`_face_plane3`.
    Called with a literal mode, so each caller's loop keeps only its mode.

    With X the normal's numerator (x = X/s), u = X/m, m = max(|X|, ε·|s|) and σ = sign(s):
    n = σ·u, and the share of ∂L/∂n, over s, is ``(σ·∂L/∂n − u·(u·σ·∂L/∂n))/m``; the
    normalization leaves the mean its part only where m is ε·|s| (n then scales with x).
    """
    dt = type(dc)
    zero, one = dt(0.0), dt(1.0)
    sig = sp[0] + dc * sp[1] + dr * sp[2]
    inv = one / sig
    if has_colors:
        ar = (pa[0] + dc * pa[1] + dr * pa[2]) * inv
        ag = (pa[3] + dc * pa[4] + dr * pa[5]) * inv
        ab = (pa[6] + dc * pa[7] + dr * pa[8]) * inv
    else:
        ar = ag = ab = gray
    if mode == 0:  # the albedo: no normal, no light
        qa0, qa1, qa2 = g0 * inv, g1 * inv, g2 * inv
        mean = (g0 * ar + g1 * ag + g2 * ab) * inv if has_colors else zero
        return zero, zero, zero, qa0, qa1, qa2, mean, zero, zero, zero
    xx = pn[0] + dc * pn[1] + dr * pn[2]
    xy = pn[3] + dc * pn[4] + dr * pn[5]
    xz = pn[6] + dc * pn[7] + dr * pn[8]
    length = math.sqrt(xx * xx + xy * xy + xz * xz)
    floor = dt(1e-20) * abs(sig)
    rm = one / max(length, floor)
    full = length >= floor  # else n scales with x: the mean keeps the normal's part
    ux, uy, uz = xx * rm, xy * rm, xz * rm
    if mode == 2:  # n·½ + ½: σ·∂L/∂n = σ·g/2
        h = dt(0.5) if sig > 0 else dt(-0.5)
        sx, sy, sz = h * g0, h * g1, h * g2
        us = ux * sx + uy * sy + uz * sz
        proj = us if full else zero
        qx, qy, qz = (sx - ux * proj) * rm, (sy - uy * proj) * rm, (sz - uz * proj) * rm
        mean = zero if full else us * inv
        return qx, qy, qz, zero, zero, zero, mean, zero, zero, zero
    lx, ly, lz = light
    ex, ey, ez = eye
    px = pp[0] + dc * pp[1] + dr * pp[2]
    py = pp[3] + dc * pp[4] + dr * pp[5]
    pz = pp[6] + dc * pp[7] + dr * pp[8]
    dot = xx * (ex * sig - px) + xy * (ey * sig - py) + xz * (ez * sig - pz)
    ul = ux * lx + uy * ly + uz * lz
    tau = -one if (dot < 0) != (sig < 0) else one  # s·σ: d = s·(n·l) = τ·(u·l)
    d = tau * ul
    scale = ambient + (one - ambient) * max(d, zero)
    qa0, qa1, qa2 = g0 * scale * inv, g1 * scale * inv, g2 * scale * inv
    # clamp_min passes the gradient at its bound, as PyTorch's
    ht = tau * (g0 * ar + g1 * ag + g2 * ab) * (one - ambient) if d >= 0 else zero
    proj = ul if full else zero
    k = ht * rm
    qx, qy, qz = (lx - ux * proj) * k, (ly - uy * proj) * k, (lz - uz * proj) * k
    mean = zero if full else ht * ul
    if has_colors:
        mean += (qa0 * ar + qa1 * ag + qa2 * ab) * sig  # ga·a, from the shares ga/s
    return qx, qy, qz, qa0, qa1, qa2, mean * inv, ht * ux, ht * uy, ht * uz


@njit(cache=True, inline="always")
def _sum3(acc, j, q, dc, dr):
    """acc's sums of quantity j (Σ q, Σ Δc·q, Σ Δr·q) with one pixel's q added."""
    return acc[3 * j] + q, acc[3 * j + 1] + dc * q, acc[3 * j + 2] + dr * q


# The face sums of the backward (FACE_SUMS): for each of 7 quantities q — the normal's
# gradient / s (3), the albedo's or uv's (3), the mean m / s (1), with s = Σd the pixel's
# barycentric denominator — Σ q, Σ Δc·q and Σ Δr·q over the face's pixels, Δc, Δr their
# column and row from the face's reference pixel. Every gradient a face passes to its
# corners is a combination of these (the edge functions are linear in Δc and Δr).
FACE_SUMS = 21


@njit(cache=True, inline="always")
def _face_sums(acc, dc, dr, inv, gx, gy, gz, ga0, ga1, ga2, mean):
    """acc (FACE_SUMS,) plus one pixel's shares: the normal's gradient g, the albedo's or uv's
    ga and the mean, each over s (1/s = inv), at Δc = dc, Δr = dr. Scalars only."""
    return (
        _sum3(acc, 0, gx * inv, dc, dr)
        + _sum3(acc, 1, gy * inv, dc, dr)
        + _sum3(acc, 2, gz * inv, dc, dr)
        + _sum3(acc, 3, ga0 * inv, dc, dr)
        + _sum3(acc, 4, ga1 * inv, dc, dr)
        + _sum3(acc, 5, ga2 * inv, dc, dr)
        + _sum3(acc, 6, mean * inv, dc, dr)
    )


@njit(cache=True, inline="always")
def _sum2(run, j, q, t):
    """run's sums of quantity j (Σ q, Σ t·q) with the share q at step t added."""
    return run[2 * j] + q, run[2 * j + 1] + t * q


@njit(cache=True, inline="always")
def _run_sums(run, t, inv, gx, gy, gz, ga0, ga1, ga2, mean):
    """run (14,) plus the shares of a run's pixel at step t (:func:`_face_sums`'s quantities,
    over s: 1/s = inv): Σ q and Σ t·q for each. Scalars only."""
    return (
        _sum2(run, 0, gx * inv, t)
        + _sum2(run, 1, gy * inv, t)
        + _sum2(run, 2, gz * inv, t)
        + _sum2(run, 3, ga0 * inv, t)
        + _sum2(run, 4, ga1 * inv, t)
        + _sum2(run, 5, ga2 * inv, t)
        + _sum2(run, 6, mean * inv, t)
    )


@njit(cache=True, inline="always")
def _fold3(acc, run, j, col, row):
    """Quantity j's face sums (:func:`_face_sums`) plus a run's (:func:`_run_sums`) that starts
    col columns and row rows from the face's reference pixel: Σ Δc·q = col·Σ q + Σ t·q."""
    sq, tq = run[2 * j], run[2 * j + 1]
    return acc[3 * j] + sq, acc[3 * j + 1] + (col * sq + tq), acc[3 * j + 2] + row * sq


@njit(cache=True, inline="always")
def _fold_run(acc, run, col, row):
    """The face sums acc (FACE_SUMS) plus a run's sums run (14) (:func:`_fold3`)."""
    return (
        _fold3(acc, run, 0, col, row)
        + _fold3(acc, run, 1, col, row)
        + _fold3(acc, run, 2, col, row)
        + _fold3(acc, run, 3, col, row)
        + _fold3(acc, run, 4, col, row)
        + _fold3(acc, run, 5, col, row)
        + _fold3(acc, run, 6, col, row)
    )


@njit(cache=True, inline="always")
def _prefetch_run(grad_rgb, grouped, e, n_ent, row0, w):
    """Prefetch the image gradient grad_rgb (B·H·W, 3) of the first and last pixel of entry e
    of grouped (rows: face, row, column, length; a run when its length is positive) of the
    view whose first image row is row0, when e < n_ent. The faces' gathers of the gradient
    would otherwise wait on memory (the image's rows are taken out of order)."""
    e = min(e, n_ent - 1)
    p = (row0 + grouped[e, 1]) * w + grouped[e, 2]
    _prefetch(grad_rgb, p)
    _prefetch(grad_rgb, p + max(grouped[e, 3], 1) - 1)


@njit(cache=True, inline="always")
def _corner_sums(table, t, row, sums, j0):
    """(E, E_c, E_r) of a face's corner through table (B|1,V,3) row t: from the face's sums
    (:func:`_face_sums`, FACE_SUMS), those of its value · the gradient of quantities
    j0..j0+2 (/s), plain and Δc-, Δr-weighted."""
    v0, v1, v2 = table[t, row, 0], table[t, row, 1], table[t, row, 2]
    b0, b1, b2 = 3 * j0, 3 * j0 + 3, 3 * j0 + 6
    return (
        v0 * sums[b0] + v1 * sums[b1] + v2 * sums[b2],
        v0 * sums[b0 + 1] + v1 * sums[b1 + 1] + v2 * sums[b2 + 1],
        v0 * sums[b0 + 2] + v1 * sums[b1 + 2] + v2 * sums[b2 + 2],
    )


@njit(cache=True, inline="always")
def _add_uv_sums(ef, uvs, row, sums):
    """(E, E_c, E_r) of :func:`_corner_sums` plus the texture coordinates' share (uvs (T,2)
    row; the uv gradients in the albedo slots 3 and 4 of the face's sums)."""
    u, w = uvs[row, 0], uvs[row, 1]
    return (
        ef[0] + u * sums[9] + w * sums[12],
        ef[1] + u * sums[10] + w * sums[13],
        ef[2] + u * sums[11] + w * sums[14],
    )


@njit(cache=True, inline="always")
def _scatter_face_plane(grad, t, a, b, k, d, q, s_row, sums, j0):
    """grad[t, corner] += Σ over the face's pixels of b_corner·g for the gradient g of
    quantities j0..j0+2 (/s), from its sums (:func:`_face_sums`): b_i·s = d_i + Δc·q_i +
    Δr·s_i, with the edge functions d (3) at the face's reference pixel and their steps q (3)
    per column and s_row (3) per row."""
    for ch in range(3):
        base = 3 * (j0 + ch)
        g1, gc, gr = sums[base], sums[base + 1], sums[base + 2]
        grad[t, a, ch] += d[0] * g1 + q[0] * gc + s_row[0] * gr
        grad[t, b, ch] += d[1] * g1 + q[1] * gc + s_row[1] * gr
        grad[t, k, ch] += d[2] * g1 + q[2] * gc + s_row[2] * gr


@njit(cache=True, inline="always")
def _face_bary_backward(grad_hv, v, corners, pr, pc, x, y, wc, e):
    """Add to grad_hv (B,V,3) the gradient of a face's barycentrics w.r.t. its corners' (X, Y,
    w) from e[i] = (E_i, E_c,i, E_r,i): the sums of e_i = ∂L/∂d_i over its pixels, plain and
    weighted by Δc, Δr from its reference pixel, whose center is (pr, pc), where the corners'
    shifted coordinates are x, y (3 each; clip w: wc).

    Per pixel (as :func:`_bary_grad_at`), with j1, j2 the corners after j: ∂L/∂X_j =
    e_j2·y_j1 − e_j1·y_j2 and ∂L/∂Y_j = e_j1·x_j2 − e_j2·x_j1, where y_i = y_i(ref) − Δr·w_i
    and x_i = x_i(ref) − Δc·w_i; ∂L/∂w_j = −px·∂L/∂X_j − py·∂L/∂Y_j, whose Δc·Δr terms
    cancel: every sum over the face follows from E, E_c and E_r.
    """
    for j in range(3):
        j1, j2 = (j + 1) % 3, (j + 2) % 3
        e1, c1, r1 = e[j1]
        e2, c2, r2 = e[j2]
        gx = (y[j1] * e2 - wc[j1] * r2) - (y[j2] * e1 - wc[j2] * r1)
        gy = (x[j2] * e1 - wc[j2] * c1) - (x[j1] * e2 - wc[j1] * c2)
        hx = y[j1] * c2 - y[j2] * c1  # Σ Δc·∂L/∂X_j, less its Δc·Δr terms
        hy = x[j2] * r1 - x[j1] * r2  # Σ Δr·∂L/∂Y_j, less the same
        row = corners[j]
        grad_hv[v, row, 0] += gx
        grad_hv[v, row, 1] += gy
        grad_hv[v, row, 2] += -(pc * gx + hx) - (pr * gy + hy)


@njit(cache=True, error_model="numpy", fastmath={"contract", "reassoc"}, nogil=True)
def _render_backward(
    hv, faces, resolution, normals, colors, points, eye, light, shade, face_id, pairs,
    pair_colors, uvs, uv_faces, texels, levels, tex_size, grad_rgb, grad_alpha, grad_hv,
    grad_normals, grad_colors, grad_light, grad_texels, grad_background, v_lo, v_hi,
):  # fmt: skip
    """Gradients of :func:`_render_forward` of views v_lo to v_hi − 1, whose pairs and
    pair_colors it returned, for grad_rgb (B·H·W, 3) and grad_alpha (B·H·W,) (0 rows: zero):
    accumulated into grad_hv (B,V,3), grad_normals, grad_colors (like their tables; any
    (·,V,3) table when colors has no rows), grad_light (like light) and grad_texels (like
    texels); grad_background (B·H·W, 3) written unless it has 0 rows. It writes grad_hv and
    grad_background only at those views, and runs without the GIL: threads may take
    disjoint view ranges at once, each with its own tables shared by views."""
    h, w = resolution[0], resolution[1]
    hw = h * w
    dt = hv.dtype.type
    mode, gray, ambient = int(shade[0]), dt(shade[1]), dt(shade[2])
    half, zero = dt(0.5), dt(0.0)
    want_bg = grad_background.shape[0] > 0
    want_alpha = grad_alpha.shape[0] > 0
    has_colors = colors.shape[0] > 0
    textured = uv_faces.shape[0] > 0 and not has_colors  # the albedo: colors, texture, gray
    n_tex_views = _texture_views(texels, levels)
    n_levels, tex_w, tex_h = levels.shape[0], tex_size[0], tex_size[1]
    flat_hv = hv.reshape((-1, 3))  # rows v·V + vertex, as the pairs' edge ends
    # silhouettes first: the blend's gradient w.r.t. the edge ends, and w.r.t. the
    # unblended colors of the near and the far pixel of each pair, merged below view by view
    n_pairs = pairs.shape[0]
    corr_pixel = np.empty(2 * n_pairs, np.int64)
    corr = np.empty((2 * n_pairs, 3), hv.dtype)
    for m in range(n_pairs):
        ahead = min(m + PAIRS_AHEAD, n_pairs - 1)  # (their gradients are gathers too)
        _prefetch(grad_rgb, pairs[ahead, 0])
        _prefetch(grad_rgb, pairs[ahead, 1])
        ax, ay = _pixel(flat_hv, pairs[m, 2])
        bx, by = _pixel(flat_hv, pairs[m, 3])
        t, raw, e_i, e_o, cix, ciy, cox, coy, vax, vay, dx, dy = _crossing_at(
            pairs, m, w, hw, ax, ay, bx, by
        )
        corr_pixel[2 * m], corr_pixel[2 * m + 1] = pairs[m, 0], pairs[m, 1]
        if t > half:  # the far pixel q gained (t − ½)·(near − far)
            q, gain, src, dst = pairs[m, 1], t - half, 0, 1
        else:  # the near pixel q gained (½ − t)·(far − near)
            q, gain, src, dst = pairs[m, 0], half - t, 1, 0
        g_t = zero
        for ch in range(3):
            g = grad_rgb[q, ch]
            g_t += g * (pair_colors[m, src, ch] - pair_colors[m, dst, ch])
            corr[2 * m + src, ch], corr[2 * m + dst, ch] = gain * g, -gain * g
        if want_alpha:
            g_t += grad_alpha[q] * (pair_colors[m, src, 3] - pair_colors[m, dst, 3])
        if t <= half:  # t − ½ and ½ − t move oppositely with t
            g_t = -g_t
        if not (raw >= zero and raw <= dt(1.0)):
            continue  # clamped: t does not move with the edge
        gax, gay, gbx, gby = _crossing_grad(g_t, e_i, e_o, cix, ciy, cox, coy, vax, vay, dx, dy)
        _project_backward(hv, pairs[m, 2], gax, gay, grad_hv)
        _project_backward(hv, pairs[m, 3], gbx, gby, grad_hv)
    # the forward lists the pairs view after view, so the corrections need no sort
    next_corr, n_corr = 0, corr_pixel.shape[0]
    # Per view, its covered pixels are taken face by face: the runs (the pixels of a row
    # showing one face) in pixel order and the silhouette corrections of the view are listed,
    # grouped by face (a counting sort), and each face's pixels are gathered into flat
    # buffers (column and row from the face's reference pixel, its first, and the image
    # gradient) that one branch-free loop shades again and pushes the gradient through
    # (vector instructions across all the face's pixels, about 60 at 10k faces 512²); the
    # shares add up to the face's sums, which its corners get once. A correction is a pixel
    # of its own with the correction as its gradient: everything is linear in the image
    # gradient. Entries: face, row, column, and the run's length, or −(correction index).
    n_faces = faces.shape[0]
    n_entries = hw + n_corr
    entries = np.empty((n_entries, 4), np.int32)
    grouped = np.empty((n_entries, 4), np.int32)
    # per face of the view: its entries, then its end (int32: in the L1 cache at 10k faces)
    count = np.zeros(n_faces, np.int32)
    seen = np.empty(n_faces, np.int64)  # the faces of the view, in pixel order
    # a face's pixels, padded with zero gradients to whole LANES (see below)
    n_buf = n_entries + LANES
    buf_dc, buf_dr = np.empty(n_buf, hv.dtype), np.empty(n_buf, hv.dtype)
    buf_g0, buf_g1 = np.empty(n_buf, hv.dtype), np.empty(n_buf, hv.dtype)
    buf_g2 = np.empty(n_buf, hv.dtype)
    starts = np.empty(w + 1, np.int64)  # a row's stretches (:func:`_row_stretches`)
    for v in range(v_lo, v_hi):
        tn, tc = min(v, normals.shape[0] - 1), min(v, colors.shape[0] - 1)
        tp, tl = min(v, points.shape[0] - 1), min(v, light.shape[0] - 1)
        lx, ly, lz = light[tl, 0], light[tl, 1], light[tl, 2]
        t_view = min(v, n_tex_views - 1)
        ex, ey, ez = eye[v, 0], eye[v, 1], eye[v, 2]
        albedo, ta = (colors, tc) if has_colors else (normals, tn)  # (see _run_planes)
        light_v, eye_v = (lx, ly, lz), (ex, ey, ez)
        glx = gly = glz = zero
        n_ent, n_seen = 0, 0
        for r in range(h):
            for i in range(_row_stretches(face_id, v, r, w, starts)):
                c, end = starts[i], starts[i + 1]
                f = face_id[v, r, c]
                if f < 0:
                    if want_bg:  # the silhouette corrections are added below
                        for p in range((v * h + r) * w + c, (v * h + r) * w + end):
                            for ch in range(3):
                                grad_background[p, ch] = grad_rgb[p, ch]
                    continue
                if count[f] == 0:
                    seen[n_seen] = f
                    n_seen += 1
                count[f] += 1
                entries[n_ent, 0], entries[n_ent, 1] = f, r
                entries[n_ent, 2], entries[n_ent, 3] = c, end - c
                n_ent += 1
        view_end = (v + 1) * hw
        while next_corr < n_corr and corr_pixel[next_corr] < view_end:
            qc = next_corr
            next_corr += 1
            p = corr_pixel[qc]
            r = (p - v * hw) // w
            c = p - v * hw - r * w
            f = face_id[v, r, c]
            if f < 0:
                if want_bg:
                    for ch in range(3):
                        grad_background[p, ch] += corr[qc, ch]
                continue
            count[f] += 1
            entries[n_ent, 0], entries[n_ent, 1] = f, r
            entries[n_ent, 2], entries[n_ent, 3] = c, -qc
            n_ent += 1
        # group by face (stable: a face's first entry is its first run)
        start = 0
        for m in range(n_seen):
            f = seen[m]
            start, count[f] = start + count[f], start
        for e in range(n_ent):
            f = entries[e, 0]
            slot = count[f]
            count[f] = slot + 1
            for j in range(4):
                grouped[slot, j] = entries[e, j]
        begin = 0
        for m in range(n_seen):
            f = seen[m]
            stop = count[f]
            count[f] = 0
            r0, c0 = grouped[begin, 1], grouped[begin, 2]
            a, b, k, pr, pc, x0, x1, x2, y0, y1, y2, d0, d1, d2, q0, q1, q2, wa, wb, wk = (
                _run_start(hv, faces, f, v, r0, c0)
            )
            # the edge functions' steps per row: ∂d_i/∂y = w_j·x_k − x_j·w_k
            s_row = (wb * x2 - x1 * wk, wk * x0 - x2 * wa, wa * x1 - x0 * wb)
            d, q = (d0, d1, d2), (q0, q1, q2)
            pn = _face_plane3(normals, tn, a, b, k, d, q, s_row)
            pp = _face_plane3(points, tp, a, b, k, d, q, s_row)
            pa = _face_plane3(albedo, ta, a, b, k, d, q, s_row)
            first, begin = begin, stop
            seven = (zero, zero, zero, zero, zero, zero, zero)
            acc = seven + seven + seven
            if textured:  # texture lookups and scatters stay one pixel at a time
                uvp = _run_uv_planes(
                    uvs, uv_faces, f, d0, d1, d2, q0, q1, q2, s_row[0], s_row[1], s_row[2]
                )
                sum_q, sum_r = q0 + q1 + q2, s_row[0] + s_row[1] + s_row[2]
                for e in range(first, stop):  # run by run: its planes, shifted to its start
                    _prefetch_run(grad_rgb, grouped, e + RUNS_AHEAD, n_ent, v * h, w)
                    col, row = dt(grouped[e, 2] - c0), dt(grouped[e, 1] - r0)
                    n, p = grouped[e, 3], (v * h + grouped[e, 1]) * w + grouped[e, 2]
                    e_run = (
                        d0 + col * q0 + row * s_row[0],
                        d1 + col * q1 + row * s_row[1],
                        d2 + col * q2 + row * s_row[2],
                    )
                    pn_run, pp_run = _shift_planes(pn, col, row), _shift_planes(pp, col, row)
                    uvp_run = _shift_uv_planes(uvp, col, row)
                    run = seven + seven
                    for t in range(max(n, 1)):
                        if n > 0:
                            g0, g1, g2 = grad_rgb[p + t, 0], grad_rgb[p + t, 1], grad_rgb[p + t, 2]
                        else:  # a silhouette correction
                            g0, g1, g2 = corr[-n, 0], corr[-n, 1], corr[-n, 2]
                        # the forward's values again (written out here rather than in a
                        # helper: arrays in an inlined helper with branches cost reference
                        # counting)
                        inv, _, _, _, x, y, z, nx, ny, nz, length_m, length, s = _run_pixel(
                            dt(t), e_run[0], e_run[1], e_run[2], q0, q1, q2, pn_run, pp_run,
                            ex, ey, ez,
                        )  # fmt: skip
                        tu, tw, udc, vdc, udr, vdr = _uv_step(uvp_run, dt(t), inv, sum_q, sum_r)
                        lo, hi, frac = _mip_choice(n_levels, tex_w, tex_h, udc, vdc, udr, vdr)
                        # the levels' records read here, not in a helper (see the note above
                        # :func:`_run_uv_planes`)
                        lh, lw = levels[lo, 1], levels[lo, 2]
                        fp_lo = _texel_footprint(levels[lo, 0] + t_view * lh * lw, lw, lh, tu, tw)
                        fp_hi = fp_lo
                        if frac > 0:  # between two levels
                            lh, lw = levels[hi, 1], levels[hi, 2]
                            fp_hi = _texel_footprint(
                                levels[hi, 0] + t_view * lh * lw, lw, lh, tu, tw
                            )
                            ar, ag, ab = _trilinear(texels, fp_lo, fp_hi, frac)
                        else:  # one level: magnified, or no mip levels (the same value)
                            ar, ag, ab = _bilinear(texels, fp_lo)
                        gx, gy, gz, ga0, ga1, ga2, g_d = _shade_grad(
                            mode, ambient, nx, ny, nz, length_m, length, s, lx, ly, lz, ar, ag, ab,
                            g0, g1, g2, zero, zero, zero,
                        )  # fmt: skip
                        if frac > 0:
                            gu, gv = _trilinear_backward(
                                texels, grad_texels, fp_lo, fp_hi, frac, ga0, ga1, ga2
                            )
                        else:
                            gu, gv = _bilinear_backward(
                                texels, grad_texels, fp_lo, dt(1.0), ga0, ga1, ga2
                            )
                        glx, gly, glz = glx + g_d * nx, gly + g_d * ny, glz + g_d * nz
                        mean = gx * x + gy * y + gz * z + gu * tu + gv * tw
                        run = _run_sums(run, dt(t), inv, gx, gy, gz, gu, gv, zero, mean)
                    acc = _fold_run(acc, run, col, row)
            else:  # branch-free over the face's pixels: vector instructions
                n_px = 0
                for e in range(first, stop):
                    _prefetch_run(grad_rgb, grouped, e + RUNS_AHEAD, n_ent, v * h, w)
                    col, row, n = dt(grouped[e, 2] - c0), dt(grouped[e, 1] - r0), grouped[e, 3]
                    if n > 0:
                        src = np.uint64((v * h + grouped[e, 1]) * w + grouped[e, 2])
                        at = np.uint64(n_px)
                        for j in range(np.uint64(n)):
                            buf_dc[at + j], buf_dr[at + j] = col + dt(j), row
                            buf_g0[at + j] = grad_rgb[src + j, 0]
                            buf_g1[at + j] = grad_rgb[src + j, 1]
                            buf_g2[at + j] = grad_rgb[src + j, 2]
                        n_px += n
                    else:  # a silhouette correction
                        qc = -n
                        buf_dc[n_px], buf_dr[n_px] = col, row
                        buf_g0[n_px], buf_g1[n_px] = corr[qc, 0], corr[qc, 1]
                        buf_g2[n_px] = corr[qc, 2]
                        n_px += 1
                # a tail of 2 or more pixels is padded to a whole vector (the zero gradients add
                # nothing); one pixel is cheaper alone
                while n_px % LANES > 1:
                    buf_dc[n_px] = buf_dr[n_px] = buf_g0[n_px] = buf_g1[n_px] = buf_g2[n_px] = zero
                    n_px += 1
                # one loop per shading mode (a literal mode in :func:`_lane_grad`), written
                # out three times: a helper taking the face's buffers would count their
                # references once per face
                sp = (d0 + d1 + d2, q0 + q1 + q2, s_row[0] + s_row[1] + s_row[2])
                one = dt(1.0)
                if mode == 1:
                    for i in range(np.uint64(n_px)):
                        dc, dr = buf_dc[i], buf_dr[i]
                        qx, qy, qz, qa0, qa1, qa2, qm, gl0, gl1, gl2 = _lane_grad(
                            1, dc, dr, sp, pn, pp, pa, has_colors, gray, ambient, light_v, eye_v,
                            buf_g0[i], buf_g1[i], buf_g2[i],
                        )  # fmt: skip
                        glx, gly, glz = glx + gl0, gly + gl1, glz + gl2
                        acc = _face_sums(acc, dc, dr, one, qx, qy, qz, qa0, qa1, qa2, qm)
                elif mode == 0:
                    for i in range(np.uint64(n_px)):
                        dc, dr = buf_dc[i], buf_dr[i]
                        qx, qy, qz, qa0, qa1, qa2, qm, _, _, _ = _lane_grad(
                            0, dc, dr, sp, pn, pp, pa, has_colors, gray, ambient, light_v, eye_v,
                            buf_g0[i], buf_g1[i], buf_g2[i],
                        )  # fmt: skip
                        acc = _face_sums(acc, dc, dr, one, qx, qy, qz, qa0, qa1, qa2, qm)
                else:
                    for i in range(np.uint64(n_px)):
                        dc, dr = buf_dc[i], buf_dr[i]
                        qx, qy, qz, qa0, qa1, qa2, qm, _, _, _ = _lane_grad(
                            2, dc, dr, sp, pn, pp, pa, has_colors, gray, ambient, light_v, eye_v,
                            buf_g0[i], buf_g1[i], buf_g2[i],
                        )  # fmt: skip
                        acc = _face_sums(acc, dc, dr, one, qx, qy, qz, qa0, qa1, qa2, qm)
            # e_i = (∂L/∂b_i − m)/s per pixel, summed plain, Δc- and Δr-weighted (slot 6: m)
            ms = (acc[18], acc[19], acc[20])
            ea = _corner_sums(normals, tn, a, acc, 0)
            eb = _corner_sums(normals, tn, b, acc, 0)
            ek = _corner_sums(normals, tn, k, acc, 0)
            if has_colors:
                ca = _corner_sums(colors, tc, a, acc, 3)
                cb = _corner_sums(colors, tc, b, acc, 3)
                ck = _corner_sums(colors, tc, k, acc, 3)
                ea = (ea[0] + ca[0], ea[1] + ca[1], ea[2] + ca[2])
                eb = (eb[0] + cb[0], eb[1] + cb[1], eb[2] + cb[2])
                ek = (ek[0] + ck[0], ek[1] + ck[1], ek[2] + ck[2])
                _scatter_face_plane(grad_colors, tc, a, b, k, d, q, s_row, acc, 3)
            elif textured:
                ea = _add_uv_sums(ea, uvs, uv_faces[f, 0], acc)
                eb = _add_uv_sums(eb, uvs, uv_faces[f, 1], acc)
                ek = _add_uv_sums(ek, uvs, uv_faces[f, 2], acc)
            ea = (ea[0] - ms[0], ea[1] - ms[1], ea[2] - ms[2])
            eb = (eb[0] - ms[0], eb[1] - ms[1], eb[2] - ms[2])
            ek = (ek[0] - ms[0], ek[1] - ms[1], ek[2] - ms[2])
            _scatter_face_plane(grad_normals, tn, a, b, k, d, q, s_row, acc, 0)
            _face_bary_backward(
                grad_hv, v, (a, b, k), pr, pc, (x0, x1, x2), (y0, y1, y2), (wa, wb, wk),
                (ea, eb, ek),
            )  # fmt: skip
        grad_light[tl, 0] += glx
        grad_light[tl, 1] += gly
        grad_light[tl, 2] += glz
