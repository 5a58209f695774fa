"""Face set-up and binning of the z-buffer (compiled CPU path).

Reads the homogeneous pixel coordinates hv (B,V,3) of one view, the faces (F,3) and the
near/far/culling constants; writes per face its edge coefficients and inverse-depth plane
(``coef`` (F,13)), its pixel box (``boxes`` (F,4)), whether it draws and from which side
(``valid``: 0, :data:`.common.FRONT` or :data:`.common.BACK`), and the faces of each band
of :data:`.common.ROWS_PER_BAND` rows (``members``), front faces before back ones.

Rules of docs/rendering.md it follows ("The fragment path", ``zbuffer``; "Rules the kernels
follow"): the same coefficients in the same floating-point operations as the PyTorch path
(``rasterizer._zbuffer``), so the face ids match bit for bit; :data:`.common.SETUP_CHUNK`
faces at a time, gathered into one work array at constant row offsets and set up in one
branch-free loop that compiles to vector instructions; boxes computed in hv's dtype (no
int64 compares); no arrays passed into helpers with branches. No fastmath.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .common import BACK, FRONT, LANES, ROWS_PER_BAND, SETUP_CHUNK, SETUP_ROWS


@njit(cache=True, error_model="numpy")
def _setup_faces(hv, faces, v, resolution, consts, coef, boxes, valid, work):
    """Rows f of coef (F,13), boxes (F,4) and valid (F,) of :func:`_setup_view` for every face
    of view v; the rows of faces that are not valid are left with unused values.

    :data:`SETUP_CHUNK` faces at a time, in work (:data:`SETUP_ROWS`·SETUP_CHUNK,) of hv's
    dtype, a row of SETUP_CHUNK per value: their corners' coordinates are gathered into rows
    0–8 (x, y, w of each corner), then set up in a loop without branches (each test a
    select, each division IEEE) that the compiler turns into vector instructions across
    faces, into rows 9–21 (coef), 22–25 (the box, exact small integers) and 26 (valid); then
    copied into the faces' rows. One array at constant row offsets: the compiler sees that
    the rows do not overlap (separate arrays would need more run-time overlap checks than
    it makes, and the loop would stay scalar). Each face's operations are those of a face
    at a time, in the same order: the same values bit for bit.
    """
    h, w = resolution[0], resolution[1]
    dt = hv.dtype.type
    near, far, cull = consts[0], consts[1], consts[4] != 0
    half_w, half_h = dt(w / 2.0), dt(h / 2.0)
    half, limit, zero, one = dt(0.5), dt(max(w, h) + 1), dt(0.0), dt(1.0)
    last_c, last_r = dt(w - 1), dt(h - 1)
    # the margin exceeds the rounding error of evaluating D_i in hv's dtype, in pixels
    eps = 8.0 * np.finfo(hv.dtype).eps
    x_max, y_max = dt(w / 2.0 + 1.0), dt(h / 2.0 + 1.0)
    m_spread, m_edge, m_near = dt(64.0 * eps), dt(1e-3), dt(1e-6)
    n_faces = faces.shape[0]
    S = SETUP_CHUNK  # a row of work
    for first in range(0, n_faces, S):
        n = min(S, n_faces - first)
        for j in range(n):
            for c in range(3):
                k = faces[first + j, c]
                work[c * S + j], work[(3 + c) * S + j] = hv[v, k, 0], hv[v, k, 1]
                work[(6 + c) * S + j] = hv[v, k, 2]
        for j in range(np.uint64(n)):  # n ≤ S: the rows stay apart
            x0, x1, x2 = work[j], work[S + j], work[2 * S + j]
            y0, y1, y2 = work[3 * S + j], work[4 * S + j], work[5 * S + j]
            w0, w1, w2 = work[6 * S + j], work[7 * S + j], work[8 * S + j]
            w_min = min(min(w0, w1), w2)
            w_max = max(max(w0, w1), w2)
            # else the face straddles the eye plane: the whole screen, clipped per pixel
            ahead = w_min > 0
            px0, px1, px2 = x0 / w0, x1 / w1, x2 / w2
            py0, py1, py2 = y0 / w0, y1 / w1, y2 / w2
            lo_x, hi_x = min(min(px0, px1), px2), max(max(px0, px1), px2)
            lo_y, hi_y = min(min(py0, py1), py2), max(max(py0, py1), py2)
            nan_x = math.isnan(px0) | math.isnan(px1) | math.isnan(px2)
            nan_y = math.isnan(py0) | math.isnan(py1) | math.isnan(py2)
            lo_x = lo_x if ahead and not nan_x else zero
            hi_x = hi_x if ahead and not nan_x else limit
            lo_y = lo_y if ahead and not nan_y else zero
            hi_y = hi_y if ahead and not nan_y else limit
            lo_x, hi_x = min(max(lo_x, -one), limit), min(max(hi_x, -one), limit)
            lo_y, hi_y = min(max(lo_y, -one), limit), min(max(hi_y, -one), limit)
            # pixel (r, c) has its center at (c + ½, r + ½)
            # in hv's dtype (exact small integers): int64 lanes would need conversions that
            # AVX2 lacks and masks of another width
            c0 = max(np.ceil(lo_x - half), zero)
            r0 = max(np.ceil(lo_y - half), zero)
            c1 = min(np.floor(hi_x - half), last_c)
            r1 = min(np.floor(hi_y - half), last_r)
            cx0, cx1, cx2 = x0 - half_w * w0, x1 - half_w * w1, x2 - half_w * w2
            cy0, cy1, cy2 = y0 - half_h * w0, y1 - half_h * w1, y2 - half_h * w2
            e0, e1, e2 = cy1 * w2 - w1 * cy2, w1 * cx2 - cx1 * w2, cx1 * cy2 - cy1 * cx2
            e3, e4, e5 = cy2 * w0 - w2 * cy0, w2 * cx0 - cx2 * w0, cx2 * cy0 - cy2 * cx0
            e6, e7, e8 = cy0 * w1 - w0 * cy1, w0 * cx1 - cx0 * w1, cx0 * cy1 - cy0 * cx1
            det = cx0 * e0 + cy0 * e1 + w0 * e2
            # e − e is 0 for finite e and NaN for ±inf and NaN: one test for all nine
            zero_e = (e0 - e0) + (e1 - e1) + (e2 - e2) + (e3 - e3) + (e4 - e4) + (e5 - e5)
            finite = zero_e + (e6 - e6) + (e7 - e7) + (e8 - e8) == 0
            behind = ahead and det > 0  # seen from behind (clockwise in the image)
            draws = (w_max >= near) & (w_min <= far) & (c1 >= c0) & (r1 >= r0)
            draws = draws & (det != 0) & finite & (not (cull and behind))
            s = -one if det < 0 else one  # orients the edges: exact, as a negation
            e0, e1, e2, e3, e4, e5 = s * e0, s * e1, s * e2, s * e3, s * e4, s * e5
            e6, e7, e8 = s * e6, s * e7, s * e8
            adet = abs(det)
            pxd, pyd, pzd = (e0 + e3 + e6) / adet, (e1 + e4 + e7) / adet, (e2 + e5 + e8) / adet
            # seen from behind: 1/w is affine over the face, at most its nearest corner's; the
            # margin covers the plane's rounding at any pixel of the image, centers just off
            # an edge and the float32 rounding of the z-buffer's keys (2^-23 relative)
            apx, apy, apz = abs(pxd), abs(pyd), abs(pzd)
            spread = apx * x_max + apy * y_max + apz
            nearest = one / w_min
            margin = m_spread * spread + m_edge * (apx + apy) + m_near * nearest
            o = 9 * S + j  # coef's 13 values, the box's 4 and valid, a row apart
            work[o], work[o + S], work[o + 2 * S], work[o + 3 * S] = e0, e1, e2, e3
            work[o + 4 * S], work[o + 5 * S], work[o + 6 * S], work[o + 7 * S] = e4, e5, e6, e7
            work[o + 8 * S], work[o + 9 * S], work[o + 10 * S] = e8, pxd, pyd
            work[o + 11 * S], work[o + 12 * S] = pzd, nearest + margin
            work[o + 13 * S], work[o + 14 * S], work[o + 15 * S] = c0, r0, c1
            work[o + 16 * S] = r1
            work[o + 17 * S] = zero if not draws else dt(BACK if behind else FRONT)
        for j in range(n):
            f, o = first + j, 9 * S + j  # the rows as written above
            for i in range(13):
                coef[f, i] = work[o + i * S]
            for i in range(4):
                boxes[f, i] = int(work[o + (13 + i) * S])
            valid[f] = int(work[o + 17 * S])


@njit(cache=True)
def _setup_view(hv, faces, v, resolution, consts, coef, span, boxes, valid, members):
    """Set up every face f of view v as row f of coef (F,13), span (F,12) float64, boxes (F,4)
    and valid (F,) (:func:`_setup_faces`), and bin the valid faces into bands: the CSR
    (offsets, members) of :func:`_bin_bands` (which takes the members work array and may
    return a larger one). A face is not valid when it draws nothing: outside [near, far],
    degenerate, non-finite, culled or no pixel center in its box.

    coef: the oriented edge coefficients ``E_i = h_j × h_k`` (coefficient of x, of y,
    constant; edge i opposite corner i; image-centered pixel coordinates), the
    inverse-depth plane ``ΣE_i/|det|`` and, for a face seen from behind, a bound above the
    inverse depth of every pixel it covers (its nearest corner's, with a margin for
    rounding). valid: 0, :data:`FRONT` or :data:`BACK` (seen from behind, in front of the
    eye: drawn after the others, see :func:`_raster_band`). span, set only for boxes at
    least 2·LANES columns wide: per edge, a lower and an upper bound line (slope, intercept)
    of the covered columns of a row in pixel units, widened by a margin that covers the
    rounding of the edge test (the test itself still decides). boxes: the inclusive pixel
    box c0, r0, c1, r1.
    """
    h, w = resolution[0], resolution[1]
    work = np.empty(SETUP_ROWS * SETUP_CHUNK, hv.dtype)
    _setup_faces(hv, faces, v, resolution, consts, coef, boxes, valid, work)
    # the margin exceeds the rounding error of evaluating D_i in hv's dtype, in pixels
    eps = 8.0 * np.finfo(hv.dtype).eps
    x_max, y_max = w / 2.0 + 1.0, h / 2.0 + 1.0
    n_faces = faces.shape[0]
    for f in range(n_faces):
        if valid[f] == 0 or boxes[f, 2] - boxes[f, 0] < 2 * LANES:
            continue  # narrow: _raster_band tests its whole box rows
        # D_i(x) = (E_i1·y + E_i2) + E_i0·x ≥ 0 bounds x on one side: x ≥ or ≤
        # −(E_i1·y + E_i2)/E_i0
        for i in range(3):
            ex, ey, ez = float(coef[f, 3 * i]), float(coef[f, 3 * i + 1]), float(coef[f, 3 * i + 2])
            span[f, i], span[f, 3 + i], span[f, 6 + i], span[f, 9 + i] = 0.0, -np.inf, 0.0, np.inf
            if ex != 0.0:
                margin = eps * (abs(ey) * y_max + abs(ez) + abs(ex) * x_max) / abs(ex) + 1e-3
                slope, at0 = -ey / ex, -ez / ex + w / 2.0 - 0.5  # in columns
                if ex > 0:
                    span[f, i], span[f, 3 + i] = slope, at0 - margin
                else:
                    span[f, 6 + i], span[f, 9 + i] = slope, at0 + margin
    n_bands = (h + ROWS_PER_BAND - 1) // ROWS_PER_BAND
    return _bin_bands(boxes, valid, n_faces, n_bands, members)


@njit(cache=True)
def _bin_bands(boxes, valid, n_faces, n_bands, members):
    """(offsets (2·n_bands+1,), members) CSR lists of the valid faces (valid (F,), boxes
    (F,4)) per band of :data:`ROWS_PER_BAND` rows: band b's :data:`FRONT` faces are members
    offsets[2b] to offsets[2b+1], its :data:`BACK` faces from there to offsets[2b+2], each
    in index order. members (N,) int64 is written when it has room for all, else a larger
    array is made and returned instead: a caller that passes the returned array to the
    next view's call allocates once, not per view (each fresh block of this size costs page
    faults)."""
    counts = np.zeros(2 * n_bands + 1, np.int64)
    for f in range(n_faces):
        if valid[f]:
            slot = 2 if valid[f] == BACK else 1
            for band in range(boxes[f, 1] // ROWS_PER_BAND, boxes[f, 3] // ROWS_PER_BAND + 1):
                counts[2 * band + slot] += 1
    offsets = np.cumsum(counts)
    if members.shape[0] < offsets[-1]:
        members = np.empty(max(offsets[-1], 2 * members.shape[0]), np.int64)
    fill = offsets[:-1].copy()
    for f in range(n_faces):
        if valid[f]:
            slot = 1 if valid[f] == BACK else 0
            for band in range(boxes[f, 1] // ROWS_PER_BAND, boxes[f, 3] // ROWS_PER_BAND + 1):
                members[fill[2 * band + slot]] = f
                fill[2 * band + slot] += 1
    return offsets, members
