"""Barycentrics, attribute interpolation, compositing and geometry images of the fragment
path (compiled CPU path), forward and backward kernels.

Reads fragments (flat pixel index and face per covered pixel, as :func:`.depth.zbuffer`
gives them) with the homogeneous pixel coordinates (B,V,3); writes per fragment the
perspective-correct barycentrics (N,3) and view depth (N,), interpolated attributes (N,C),
the composite over a background with an alpha channel (P,C+1) and the dense normal and
depth images (P,4); the backward kernels write the gradients of those inputs. The autograd
Functions over them (``Barycentrics``, ``interpolate_values``, ``Composite``,
``GeometryImage``) are in :mod:`.functions`.

Rules of docs/rendering.md it follows ("The fragment path"; "Rules the kernels follow"): the
barycentrics are recomputed from the winning face in the PyTorch path's operations
(nvdiffrast's design), so the results agree with it; per-fragment helpers take arrays
without branches or only scalars; values stay in the input's dtype. No fastmath.
"""

from __future__ import annotations

from numba import njit


@njit(cache=True, inline="always")
def _edges_at(hv, faces, face, v, r, c):
    """Face ``face``'s corner vertices in view v, the center (row pr, column pc) of pixel
    (r, c) and the corners' homogeneous coordinates shifted to that center (x_i, y_i)."""
    dt = hv.dtype.type
    pr = dt(r) + dt(0.5)
    pc = dt(c) + dt(0.5)
    a, b, k = faces[face, 0], faces[face, 1], faces[face, 2]
    x0 = hv[v, a, 0] - pc * hv[v, a, 2]
    x1 = hv[v, b, 0] - pc * hv[v, b, 2]
    x2 = hv[v, k, 0] - pc * hv[v, k, 2]
    y0 = hv[v, a, 1] - pr * hv[v, a, 2]
    y1 = hv[v, b, 1] - pr * hv[v, b, 2]
    y2 = hv[v, k, 1] - pr * hv[v, k, 2]
    return a, b, k, pr, pc, x0, x1, x2, y0, y1, y2


@njit(cache=True, inline="always")
def _split_pixel(pixel, resolution):
    """(view, row, column) of a flat pixel index ``b·H·W + r·W + c``."""
    h, w = resolution[0], resolution[1]
    v = pixel // (h * w)
    rem = pixel - v * (h * w)
    return v, rem // w, rem % w


@njit(cache=True, inline="always")
def _bary_at(hv, v, a, b, k, x0, x1, x2, y0, y1, y2):
    """Perspective-correct barycentrics and view depth from the shifted corners: as the
    PyTorch path, ``D_i`` from coordinates shifted to the pixel center, ``bary = D / ΣD``."""
    d0, d1, d2 = x1 * y2 - y1 * x2, x2 * y0 - y2 * x0, x0 * y1 - y0 * x1
    s = d0 + d1 + d2
    b0, b1, b2 = d0 / s, d1 / s, d2 / s
    return b0, b1, b2, b0 * hv[v, a, 2] + b1 * hv[v, b, 2] + b2 * hv[v, k, 2]


@njit(cache=True, inline="always")
def _bary_grad_at(hv, v, a, b, k, pr, pc, x0, x1, x2, y0, y1, y2, b0, b1, b2, g0, g1, g2, gz):
    """The gradient of :func:`_bary_at`'s barycentrics (g0, g1, g2) and view depth (gz) of one
    fragment w.r.t. its corners' homogeneous pixel coordinates: (X_a, X_b, X_k, Y_a, Y_b,
    Y_k, w_a, w_b, w_k)."""
    s = (x1 * y2 - y1 * x2) + (x2 * y0 - y2 * x0) + (x0 * y1 - y0 * x1)
    # depth = Σ b_i·w_i: its gradient reaches the barycentrics and the w_i directly
    g0 = g0 + gz * hv[v, a, 2]
    g1 = g1 + gz * hv[v, b, 2]
    g2 = g2 + gz * hv[v, k, 2]
    mean = g0 * b0 + g1 * b1 + g2 * b2
    # b_i = D_i / ΣD: ∂L/∂D_j = (g_j − Σ g_i·b_i) / ΣD (one division: they are slow)
    inv_s = type(s)(1.0) / s
    e0, e1, e2 = (g0 - mean) * inv_s, (g1 - mean) * inv_s, (g2 - mean) * inv_s
    gx0 = e1 * -y2 + e2 * y1
    gx1 = e0 * y2 + e2 * -y0
    gx2 = e0 * -y1 + e1 * y0
    gy0 = e1 * x2 + e2 * -x1
    gy1 = e0 * -x2 + e2 * x0
    gy2 = e0 * x1 + e1 * -x0
    return (
        gx0,
        gx1,
        gx2,
        gy0,
        gy1,
        gy2,
        -pc * gx0 - pr * gy0 + gz * b0,
        -pc * gx1 - pr * gy1 + gz * b1,
        -pc * gx2 - pr * gy2 + gz * b2,
    )


@njit(cache=True, inline="always")
def _scatter_corners(table, t, a, b, k, g):
    """table[t, corner, ch] += g[3·ch + i] for the corners (a, b, k) = i = 0, 1, 2: the 9-tuple
    g is channel-major, as :func:`_bary_grad_at` returns it."""
    table[t, a, 0] += g[0]
    table[t, b, 0] += g[1]
    table[t, k, 0] += g[2]
    table[t, a, 1] += g[3]
    table[t, b, 1] += g[4]
    table[t, k, 1] += g[5]
    table[t, a, 2] += g[6]
    table[t, b, 2] += g[7]
    table[t, k, 2] += g[8]


@njit(cache=True, inline="always")
def _bary_backward_at(
    hv, v, a, b, k, pr, pc, x0, x1, x2, y0, y1, y2, b0, b1, b2, g0, g1, g2, gz, grad_hv
):
    """Accumulate into grad_hv (B,V,3) the gradient of :func:`_bary_at`'s barycentrics
    (g0, g1, g2) and view depth (gz) of one fragment."""
    g = _bary_grad_at(hv, v, a, b, k, pr, pc, x0, x1, x2, y0, y1, y2, b0, b1, b2, g0, g1, g2, gz)
    _scatter_corners(grad_hv, v, a, b, k, g)


@njit(cache=True)
def _barycentrics_forward(hv, faces, face, pixel, resolution, bary, view_depth):
    """Perspective-correct barycentrics bary (N,3) and view depth (N,) of fragments.

    hv: (B,V,3) homogeneous pixel coordinates; faces: (F,3) int64; face, pixel: (N,) int64
    visible face and flat pixel index of each fragment (:func:`_bary_at`).
    """
    for n in range(face.shape[0]):
        v, r, c = _split_pixel(pixel[n], resolution)
        a, b, k, pr, pc, x0, x1, x2, y0, y1, y2 = _edges_at(hv, faces, face[n], v, r, c)
        b0, b1, b2, z = _bary_at(hv, v, a, b, k, x0, x1, x2, y0, y1, y2)
        bary[n, 0], bary[n, 1], bary[n, 2] = b0, b1, b2
        view_depth[n] = z


@njit(cache=True)
def _barycentrics_backward(
    hv, faces, face, pixel, resolution, bary, grad_bary, grad_depth, grad_hv
):
    """Accumulate into grad_hv (B,V,3) the gradient of :func:`_barycentrics_forward`'s outputs."""
    for n in range(face.shape[0]):
        v, r, c = _split_pixel(pixel[n], resolution)
        a, b, k, pr, pc, x0, x1, x2, y0, y1, y2 = _edges_at(hv, faces, face[n], v, r, c)
        _bary_backward_at(
            hv, v, a, b, k, pr, pc, x0, x1, x2, y0, y1, y2,
            bary[n, 0], bary[n, 1], bary[n, 2],
            grad_bary[n, 0], grad_bary[n, 1], grad_bary[n, 2], grad_depth[n], grad_hv,
        )  # fmt: skip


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
