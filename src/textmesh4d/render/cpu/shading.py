"""Per-fragment shading and texture sampling (compiled CPU path).

The helpers read one fragment's (or run's) barycentric weights, the corner rows of the
vertex normals, points and colors, the light and eye, and for textures the uv planes, mip
levels and texels; they return the shaded color (albedo, two-sided Lambert with ambient, or
normal colors, :data:`SHADE_MODES`) and, backward, the gradients they scatter into those
tables. :func:`_shade_fragments` (and its backward) is the fragment path's ``Shade``
kernel: fragments (N,) in, colors (N,3) out. The one-pass kernels of :mod:`.forward` and
:mod:`.backward` inline the same helpers.

Rules of docs/rendering.md it follows ("Rules the kernels follow"): helpers either take
arrays and have no branches or take only scalars (numba's reference counts); the texture
lookup as separate steps (uv planes per run, value and derivatives per pixel, mip choice,
footprint, bilinear or trilinear blend), no ``log2`` where the footprint is at most a texel;
values stay in the input's dtype. Its helpers are all inlined, so the kernels that call
them decide the fastmath flags.
"""

from __future__ import annotations

import math

from numba import njit

from .common import _floor

SHADE_MODES = {"albedo": 0, "lambert": 1, "normal": 2}
"""Shading mode codes of :class:`Shade` and the one-pass render."""

# The per-fragment helpers below either take arrays and have no branches, or take only
# scalars: numba keeps reference counts on arrays passed into inlined code with branches,
# an atomic increment and decrement per fragment that cost more than the shading itself.


@njit(cache=True, inline="always")
def _lerp(table, t, k0, k1, k2, b0, b1, b2, ch):
    """Channel ch of table (B|1,V,3), view t, interpolated over the vertices k0, k1, k2."""
    return b0 * table[t, k0, ch] + b1 * table[t, k1, ch] + b2 * table[t, k2, ch]


@njit(cache=True, inline="always")
def _lerp3(table, t, k0, k1, k2, b0, b1, b2):
    """The three channels of table (B|1,V,3), view t, interpolated over k0, k1, k2."""
    return (
        _lerp(table, t, k0, k1, k2, b0, b1, b2, 0),
        _lerp(table, t, k0, k1, k2, b0, b1, b2, 1),
        _lerp(table, t, k0, k1, k2, b0, b1, b2, 2),
    )


@njit(cache=True, inline="always")
def _facing(tp, v, k0, k1, k2, b0, b1, b2, points, eye, nx, ny, nz):
    """+1, or −1 where the unit normal (nx, ny, nz) at the fragment points away from view v's
    eye (points (B|1,V,3) row tp, eye (B,3))."""
    px, py, pz = _lerp3(points, tp, k0, k1, k2, b0, b1, b2)
    dot = nx * (eye[v, 0] - px) + ny * (eye[v, 1] - py) + nz * (eye[v, 2] - pz)
    return points.dtype.type(-1.0 if dot < 0 else 1.0)


@njit(cache=True, inline="always")
def _unit(x, y, z):
    """(nx, ny, nz, m, |x|) with n = x / m, m = max(|x|, 1e-20), as normalize(eps=1e-20)."""
    length = math.sqrt(x * x + y * y + z * z)
    m = max(length, type(x)(1e-20))
    inv_m = type(x)(1.0) / m
    return x * inv_m, y * inv_m, z * inv_m, m, length


@njit(cache=True, inline="always")
def _shade_color(mode, ambient, nx, ny, nz, s, lx, ly, lz, ar, ag, ab):
    """Color of a fragment with unit normal n, facing sign s, light l, albedo a.

    As the PyTorch path (mode, :data:`SHADE_MODES`): the albedo; shading.lambert, two-sided
    (the normal flipped by s when facing away from the eye); shading.normal_color.
    """
    if mode == 0:
        return ar, ag, ab
    half = type(nx)(0.5)
    if mode == 2:
        return nx * half + half, ny * half + half, nz * half + half
    d = s * (nx * lx + ny * ly + nz * lz)
    scale = ambient + (type(nx)(1.0) - ambient) * max(d, type(nx)(0.0))
    return ar * scale, ag * scale, ab * scale


@njit(cache=True, inline="always")
def _shade_grad(
    mode, ambient, nx, ny, nz, m, length, s, lx, ly, lz, ar, ag, ab, gc0, gc1, gc2, gnx, gny, gnz
):
    """Backward of :func:`_shade_color` and :func:`_unit` for the color gradient gc and the unit
    normal's gradient gn: (gradient of the unnormalized normal (3), of the albedo (3), g_d),
    the light's gradient being g_d·n."""
    dt = type(nx)
    zero, one = dt(0.0), dt(1.0)
    ga0 = ga1 = ga2 = g_d = zero
    if mode == 0:
        ga0, ga1, ga2 = gc0, gc1, gc2
    elif mode == 2:
        gnx += dt(0.5) * gc0
        gny += dt(0.5) * gc1
        gnz += dt(0.5) * gc2
    else:
        d = s * (nx * lx + ny * ly + nz * lz)
        scale = ambient + (one - ambient) * max(d, zero)
        ga0, ga1, ga2 = gc0 * scale, gc1 * scale, gc2 * scale
        if d >= 0:  # clamp_min passes the gradient at its bound, as PyTorch's
            g_d = (gc0 * ar + gc1 * ag + gc2 * ab) * (one - ambient) * s
            gnx += g_d * lx
            gny += g_d * ly
            gnz += g_d * lz
    # n = x / max(|x|, eps)
    inv_m = one / m
    if length >= dt(1e-20):
        dot = nx * gnx + ny * gny + nz * gnz
        gx, gy, gz = (gnx - nx * dot) * inv_m, (gny - ny * dot) * inv_m, (gnz - nz * dot) * inv_m
        return gx, gy, gz, ga0, ga1, ga2, g_d
    return gnx * inv_m, gny * inv_m, gnz * inv_m, ga0, ga1, ga2, g_d


@njit(cache=True, inline="always")
def _corner_scatter(table, grad_table, t, row, bk, gx, gy, gz):
    """table[t, row]·g (the gradient of the corner's barycentric through this table), and
    grad_table[t, row] += bk·g."""
    grad_table[t, row, 0] += bk * gx
    grad_table[t, row, 1] += bk * gy
    grad_table[t, row, 2] += bk * gz
    return table[t, row, 0] * gx + table[t, row, 1] * gy + table[t, row, 2] * gz


# The texture helpers either take arrays and have no branches (see the note above
# :func:`_lerp`), or take only scalars: the kernels call them in turn, per pixel,
#
#     uvp = _run_uv_planes(...)                                # once per run
#     tu, tw, udc, vdc, udr, vdr = _uv_step(uvp, t, inv, ...)  # uv, its screen derivatives
#     lo, hi, frac = _mip_choice(...)                          # levels and weight
#     lh, lw = levels[lo, 1], levels[lo, 2]                    # (and for hi)
#     fp_lo = _texel_footprint(levels[lo, 0] + t_view * lh * lw, lw, lh, tu, tw)
#     ar, ag, ab = _trilinear(texels, fp_lo, fp_hi, frac)    # or _bilinear at one level
#
# A helper that takes arrays and branches, even in what it inlines, keeps reference counts
# on its arrays: an atomic increment and decrement per array and pixel, which once took a
# third of a textured forward's time. The kernels' bodies may branch: they read the levels'
# records (a branch-free helper reading them right after the mip choice still kept its
# count, the compiler having moved the increment into the choice's branches), and they
# make one lookup instead of two where the weight of the upper level is zero (magnified
# textures, textures without mip levels).


@njit(cache=True, inline="always")
def _run_uv_planes(uvs, uv_faces, f, d0, d1, d2, q0, q1, q2, r0, r1, r2):
    """The texture coordinates along a run of face f (:func:`_run_start`: edge functions d at
    its first pixel, their steps q per pixel right; r their steps per row down, also constant
    along a row): for u, then for v, its barycentric numerator Σ d_i·u_i, its step Σ q_i·u_i
    (as :func:`_plane`) and Σ r_i·u_i (6)."""
    c0, c1, c2 = uv_faces[f, 0], uv_faces[f, 1], uv_faces[f, 2]
    u0, u1, u2 = uvs[c0, 0], uvs[c1, 0], uvs[c2, 0]
    v0, v1, v2 = uvs[c0, 1], uvs[c1, 1], uvs[c2, 1]
    return (
        d0 * u0 + d1 * u1 + d2 * u2,
        q0 * u0 + q1 * u1 + q2 * u2,
        r0 * u0 + r1 * u1 + r2 * u2,
        d0 * v0 + d1 * v1 + d2 * v2,
        q0 * v0 + q1 * v1 + q2 * v2,
        r0 * v0 + r1 * v1 + r2 * v2,
    )


@njit(cache=True, inline="always")
def _uv_step(uvp, t, inv, sum_q, sum_r):
    """(u, v) at step t of a run with planes uvp (:func:`_run_uv_planes`) and 1/Σd = inv, and
    their derivatives per pixel right (u, v) and down (u, v), as ``texture_sampling.texture`` with
    the screen derivatives: ∂b_i/∂column = (q_i − b_i·Σq)/Σd, so ∂u/∂column =
    (Σ q_i·u_i − u·Σq)/Σd, and the same down with r (sum_q = Σq, sum_r = Σr)."""
    tu = (uvp[0] + t * uvp[1]) * inv
    tw = (uvp[3] + t * uvp[4]) * inv
    return (
        tu,
        tw,
        (uvp[1] - tu * sum_q) * inv,
        (uvp[4] - tw * sum_q) * inv,
        (uvp[2] - tu * sum_r) * inv,
        (uvp[5] - tw * sum_r) * inv,
    )


@njit(cache=True, inline="always")
def _shift_uv_planes(uvp, col, row):
    """The planes uvp (:func:`_run_uv_planes`) set up at a pixel, moved col columns and row
    rows from it (the steps stay)."""
    return (
        uvp[0] + col * uvp[1] + row * uvp[2], uvp[1], uvp[2],
        uvp[3] + col * uvp[4] + row * uvp[5], uvp[4], uvp[5],
    )  # fmt: skip


@njit(cache=True, inline="always")
def _mip_choice(n_levels, wt, ht, udc, vdc, udr, vdr):
    """(lower level, upper level, weight of the upper one) of the trilinear lookup, as
    ``texture_sampling.texture``: level log2 of the larger screen footprint in level-0 texels
    (wt × ht), clamped to the pyramid of n_levels; (0, 0, 0) for a single level."""
    dt = type(udc)
    if n_levels < 2:
        return 0, 0, dt(0.0)
    xc, yc, xr, yr = udc * wt, vdc * ht, udr * wt, vdr * ht
    fp = max(math.sqrt(xc * xc + yc * yc), math.sqrt(xr * xr + yr * yr))
    if fp <= dt(1.0):  # magnified: log2 ≤ 0 clamps to level 0 (no log2 to take)
        return 0, 1, dt(0.0)
    # math.log2 returns float64: cast back, or everything downstream of the albedo (and the
    # kernels' sums) would be promoted to float64 in a float32 render
    lod = dt(min(max(math.log2(max(fp, dt(1e-12))), 0.0), n_levels - 1.0))
    lo = min(_floor(lod), n_levels - 2)
    return lo, lo + 1, lod - dt(lo)


@njit(cache=True, inline="always")
def _texel_footprint(base, lw, lh, u, v):
    """The bilinear footprint of (u, v) in a level of lw × lh texels from texel row base
    (wrap: repeat), as ``texture_sampling.texture``: (fx, fy, the texel rows at (x0,y0), (x1,y0),
    (x0,y1), (x1,y1), lw, lh)."""
    dt = type(u)
    x = u * dt(lw) - dt(0.5)
    y = (dt(1.0) - v) * dt(lh) - dt(0.5)
    xf, yf = _floor(x), _floor(y)
    fx, fy = x - dt(xf), y - dt(yf)  # stays in u's dtype
    # Python's %, without its integer division for the coordinates inside the texture
    # (nearly all of them)
    xa = xf if xf >= 0 and xf < lw else xf % lw
    ya = yf if yf >= 0 and yf < lh else yf % lh
    xb = xa + 1 if xa + 1 < lw else 0
    yb = ya + 1 if ya + 1 < lh else 0
    q00, q10 = base + ya * lw + xa, base + ya * lw + xb
    q01, q11 = base + yb * lw + xa, base + yb * lw + xb
    return fx, fy, q00, q10, q01, q11, lw, lh


@njit(cache=True, inline="always")
def _bilinear_channel(texels, fp, ch):
    """Channel ch of the bilinear lookup of footprint fp (:func:`_texel_footprint`)."""
    fx, fy, q00, q10, q01, q11 = fp[0], fp[1], fp[2], fp[3], fp[4], fp[5]
    gx, gy = type(fx)(1.0) - fx, type(fx)(1.0) - fy
    return (texels[q00, ch] * gx + texels[q10, ch] * fx) * gy + (
        texels[q01, ch] * gx + texels[q11, ch] * fx
    ) * fy


@njit(cache=True, inline="always")
def _bilinear(texels, fp):
    """The albedo (3) of the lookup of footprint fp (:func:`_texel_footprint`)."""
    return (
        _bilinear_channel(texels, fp, 0),
        _bilinear_channel(texels, fp, 1),
        _bilinear_channel(texels, fp, 2),
    )


@njit(cache=True, inline="always")
def _trilinear(texels, fp_lo, fp_hi, frac):
    """The albedo (3) of the lookups of footprints fp_lo and fp_hi (:func:`_texel_footprint`)
    weighted 1 − frac and frac."""
    r0, g0, b0 = _bilinear(texels, fp_lo)
    r1, g1, b1 = _bilinear(texels, fp_hi)
    keep = type(frac)(1.0) - frac
    return r0 * keep + r1 * frac, g0 * keep + g1 * frac, b0 * keep + b1 * frac


@njit(cache=True, inline="always")
def _bilinear_channel_backward(texels, grad_texels, fp, g, ch):
    """Scatter g, the gradient of channel ch of footprint fp's lookup, into grad_texels:
    (∂/∂fx, ∂/∂fy)."""
    fx, fy, q00, q10, q01, q11 = fp[0], fp[1], fp[2], fp[3], fp[4], fp[5]
    gx, gy = type(fx)(1.0) - fx, type(fx)(1.0) - fy
    t00, t10, t01, t11 = texels[q00, ch], texels[q10, ch], texels[q01, ch], texels[q11, ch]
    grad_texels[q00, ch] += g * gx * gy
    grad_texels[q10, ch] += g * fx * gy
    grad_texels[q01, ch] += g * gx * fy
    grad_texels[q11, ch] += g * fx * fy
    return (
        g * ((t10 - t00) * gy + (t11 - t01) * fy),
        g * ((t01 * gx + t11 * fx) - (t00 * gx + t10 * fx)),
    )


@njit(cache=True, inline="always")
def _bilinear_backward(texels, grad_texels, fp, wgt, ga0, ga1, ga2):
    """Scatter the albedo gradient ga (3) of footprint fp's lookup (weight wgt) into
    grad_texels; return its gradient w.r.t. (u, v)."""
    fx0, fy0 = _bilinear_channel_backward(texels, grad_texels, fp, wgt * ga0, 0)
    fx1, fy1 = _bilinear_channel_backward(texels, grad_texels, fp, wgt * ga1, 1)
    fx2, fy2 = _bilinear_channel_backward(texels, grad_texels, fp, wgt * ga2, 2)
    dt = type(wgt)
    # x = u·lw − ½ and y = (1 − v)·lh − ½
    return (fx0 + fx1 + fx2) * dt(fp[6]), -(fy0 + fy1 + fy2) * dt(fp[7])


@njit(cache=True, inline="always")
def _trilinear_backward(texels, grad_texels, fp_lo, fp_hi, frac, ga0, ga1, ga2):
    """Backward of :func:`_trilinear` for the albedo gradient ga (3): scatter into
    grad_texels, return the gradient w.r.t. (u, v)."""
    gu0, gv0 = _bilinear_backward(texels, grad_texels, fp_lo, type(frac)(1.0) - frac, ga0, ga1, ga2)
    gu1, gv1 = _bilinear_backward(texels, grad_texels, fp_hi, frac, ga0, ga1, ga2)
    return gu0 + gu1, gv0 + gv1


@njit(cache=True)
def _shade_fragments(
    bary, faces, face, pixel, hw, normals, colors, albedo, points, eye, light, consts,
    out_color, out_normal, grad_color, grad_normal, grad_bary, grad_normals, grad_colors,
    grad_albedo, grad_light,
):  # fmt: skip
    """Shade fragments, forward (grad_bary has 0 rows) or backward.

    bary (N,3); faces (F,3) int64; face, pixel (N,) int64 visible face and flat pixel index
    (b·hw + …) of each fragment; hw: pixels per view; normals, points (B|1,V,3)
    vertex normals and positions; colors (B|1,V,3) vertex colors, or (0,V,3) to take albedo
    (N,3) per fragment, or both empty for the constant albedo consts[1]; eye (B,3); light
    (B|1,3) unit directions toward the light; consts: mode (:data:`SHADE_MODES`), gray,
    ambient (see :func:`_shade_color`).

    Forward: interpolated unit normals out_normal (N,3) and colors out_color (N,3).
    Backward, for grad_color (N,3) and grad_normal (N,3) (0 rows: zero): grad_bary (N,3)
    written, grad_normals, grad_colors (like their inputs; a table of the normals' shape
    when colors has no rows), grad_light (like light) accumulated into, grad_albedo (N,3)
    written unless it has 0 rows.
    """
    dt = bary.dtype.type
    mode, gray, ambient = int(consts[0]), dt(consts[1]), dt(consts[2])
    zero = dt(0.0)
    backward = grad_bary.shape[0] > 0
    for n in range(bary.shape[0]):
        v = pixel[n] // hw
        tn, tc = min(v, normals.shape[0] - 1), min(v, colors.shape[0] - 1)
        tp, tl = min(v, points.shape[0] - 1), min(v, light.shape[0] - 1)
        k0, k1, k2 = faces[face[n], 0], faces[face[n], 1], faces[face[n], 2]
        b0, b1, b2 = bary[n, 0], bary[n, 1], bary[n, 2]
        x, y, z = _lerp3(normals, tn, k0, k1, k2, b0, b1, b2)
        nx, ny, nz, m, length = _unit(x, y, z)
        if colors.shape[0] > 0:
            ar, ag, ab = _lerp3(colors, tc, k0, k1, k2, b0, b1, b2)
        elif albedo.shape[0] > 0:
            ar, ag, ab = albedo[n, 0], albedo[n, 1], albedo[n, 2]
        else:
            ar = ag = ab = gray
        s = _facing(tp, v, k0, k1, k2, b0, b1, b2, points, eye, nx, ny, nz)
        lx, ly, lz = light[tl, 0], light[tl, 1], light[tl, 2]
        if not backward:
            cr, cg, cb = _shade_color(mode, ambient, nx, ny, nz, s, lx, ly, lz, ar, ag, ab)
            out_color[n, 0], out_color[n, 1], out_color[n, 2] = cr, cg, cb
            out_normal[n, 0], out_normal[n, 1], out_normal[n, 2] = nx, ny, nz
            continue
        gnx = gny = gnz = zero
        if grad_normal.shape[0] > 0:
            gnx, gny, gnz = grad_normal[n, 0], grad_normal[n, 1], grad_normal[n, 2]
        gx, gy, gz, ga0, ga1, ga2, g_d = _shade_grad(
            mode, ambient, nx, ny, nz, m, length, s, lx, ly, lz, ar, ag, ab,
            grad_color[n, 0], grad_color[n, 1], grad_color[n, 2], gnx, gny, gnz,
        )  # fmt: skip
        gb0 = _corner_scatter(normals, grad_normals, tn, k0, b0, gx, gy, gz)
        gb1 = _corner_scatter(normals, grad_normals, tn, k1, b1, gx, gy, gz)
        gb2 = _corner_scatter(normals, grad_normals, tn, k2, b2, gx, gy, gz)
        if colors.shape[0] > 0:
            gb0 += _corner_scatter(colors, grad_colors, tc, k0, b0, ga0, ga1, ga2)
            gb1 += _corner_scatter(colors, grad_colors, tc, k1, b1, ga0, ga1, ga2)
            gb2 += _corner_scatter(colors, grad_colors, tc, k2, b2, ga0, ga1, ga2)
        grad_bary[n, 0], grad_bary[n, 1], grad_bary[n, 2] = gb0, gb1, gb2
        if grad_albedo.shape[0] > 0:
            grad_albedo[n, 0], grad_albedo[n, 1], grad_albedo[n, 2] = ga0, ga1, ga2
        grad_light[tl, 0] += g_d * nx
        grad_light[tl, 1] += g_d * ny
        grad_light[tl, 2] += g_d * nz
