"""The z-buffer: coverage and depth test per band (compiled CPU path).

Reads the set-up faces of :mod:`.setup` (coefficients, boxes, band members); writes the
band's inverse depth (``best``) and face id (``fid``) per pixel. :func:`zbuffer` runs set-up,
binning and the bands of every view and returns the covered pixels compactly (flat index,
face), as ``Fragments`` stores them; the one-pass render (:mod:`.forward`) calls
:func:`_raster_band` itself, band by band.

Rules of docs/rendering.md it follows ("The fragment path", ``zbuffer``; "Rules the kernels
follow"): the coverage and depth rules of the PyTorch path in the same floating-point
operations, so the same face ids bit for bit (ties to the lower face index, back faces
after front faces with an explicit tie rule); rows tested :data:`.common.LANES` columns at
a time without branches, with unsigned indices; the chunk's test (:func:`_depth_test`)
never stores a select of a loaded value, writes the inverse depth as a maximum
(``_max_no_nan``) and keeps its masks 32-bit compares; back faces skipped where the
16-column tiles (:data:`.common.TILE`) already hold nearer depths. No fastmath.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .common import LANES, ROWS_PER_BAND, TILE, _ceil, _floor, _max_no_nan
from .setup import _setup_view


@njit(cache=True, inline="always")
def _depth_test(x, x_last, old, held, row0, row1, row2, ex0, ex1, ex2, px, py_y, pz, inv_lo,
                inv_hi, face, ties):  # fmt: skip
    """The z-buffer's test of face ``face`` at one pixel of a chunk (:func:`_raster_band`):
    (inverse depth, face id) after it, from the pixel's (old, held). x: the column's
    image-centered x, x_last: that of the face's last column in the row; the edge functions
    ``row_i + ex_i·x``, the inverse depth ``(px·x + py_y) + pz``; ties (a literal): whether
    the face also wins a tie with a higher face (a face seen from behind). Scalars only, no
    branch once ties is known: the chunk's loop becomes vector instructions.

    The new inverse depth is a maximum (one instruction), not a select of the loaded value,
    which the compiler turns into a masked store (vmaskmovps), slow on some CPUs (AMD Zen 3:
    the next face's loads of those pixels wait on it); a hit is nearer than old or ties it,
    so the maximum is the select's value. Every mask is a compare of 32-bit lanes when hv is
    float32: a bool broadcast among them (hence the literal ties rather than a flag) or a
    lane-index compare in 64 bits made the compiler pack the masks to 16 bits and back.
    """
    inv = (px * x + py_y) + pz
    key = np.float32(inv)
    inside = (row0 + ex0 * x >= 0) & (row1 + ex1 * x >= 0) & (row2 + ex2 * x >= 0)
    inside = inside & (inv >= inv_lo) & (inv <= inv_hi) & (x <= x_last)
    # −inf outside: it never beats old, nor ties a face (held ≥ 0 holds a finite key)
    cand = key if inside else np.float32(-np.inf)
    hit = cand > old
    if ties:  # index order: a back face comes after the others, so it wins ties with higher
        hit = hit | ((cand == old) & (face < held))
    return _max_no_nan(old, cand), face if hit else held


@njit(cache=True)
def _raster_band(band, offsets, members, coef, span, boxes, h, consts, xcol, best, fid):
    """Z-buffer of one band of rows: fid (ROWS_PER_BAND, W + LANES) int32 gets the visible face
    (−1 where none) in its first W columns, best the float32 inverse depth of it (work space).

    Every pixel of a face's box row is tested exactly: all three ``D_i = (E_i1·y + E_i2) +
    E_i0·x ≥ 0``, the inverse depth ``(P_0·x + P_1·y) + P_2`` within [1/far, 1/near], nearest
    wins (ties: the lower face). The columns are tested :data:`LANES` at a time without
    branches, which the compiler turns into vector instructions; rows of boxes wider than two
    chunks are first narrowed to the face's span lines. xcol (W + LANES,): the image-centered
    x of each column's center.

    The faces seen from behind (:data:`BACK`) come after the others (:func:`_bin_bands`):
    a tie then goes to the lower face explicitly, so the ids are those of index order. By
    then the nearer surface is mostly drawn: a back face is skipped in the band where every
    pixel of the band's :data:`TILE`-column tiles that its box spans already holds a nearer
    inverse depth than any of its own pixels can have (coef[f, 12]). On a closed mesh seen
    from outside no face seen from behind is visible, and most are skipped so.
    """
    dt = coef.dtype.type
    inv_lo, inv_hi = consts[2], consts[3]
    row_lo = band * ROWS_PER_BAND
    row_hi = min(row_lo + ROWS_PER_BAND, h) - 1
    w = best.shape[1] - LANES
    best[:, :] = -np.inf
    fid[:, :] = -1
    n_tiles = (w + TILE - 1) // TILE
    far_band = np.empty(n_tiles, np.float32)  # each tile's farthest pixel in the band
    for group in range(2):
        back = group == 1
        lo_m, hi_m = offsets[2 * band + group], offsets[2 * band + group + 1]
        if back and hi_m > lo_m:
            # each tile's least inverse depth over the band: a tree of minima per row, not a
            # chain of dependent ones (written out here: arrays passed into an inlined helper
            # with branches cost reference counting)
            for t in range(n_tiles):
                far = np.float32(np.inf)
                q = np.uint64(t * TILE)
                for i in range(ROWS_PER_BAND):
                    if t * TILE + TILE <= w:
                        m0 = min(best[i, q], best[i, q + 1])
                        m1 = min(best[i, q + 2], best[i, q + 3])
                        m2 = min(best[i, q + 4], best[i, q + 5])
                        m3 = min(best[i, q + 6], best[i, q + 7])
                        m4 = min(best[i, q + 8], best[i, q + 9])
                        m5 = min(best[i, q + 10], best[i, q + 11])
                        m6 = min(best[i, q + 12], best[i, q + 13])
                        m7 = min(best[i, q + 14], best[i, q + 15])
                        m0, m2, m4, m6 = min(m0, m1), min(m2, m3), min(m4, m5), min(m6, m7)
                        far = min(far, min(min(m0, m2), min(m4, m6)))
                    else:  # the last, partial tile
                        for c in range(t * TILE, w):
                            far = min(far, best[i, c])
                far_band[t] = far
        for m in range(lo_m, hi_m):
            f = members[m]
            c0, c1 = boxes[f, 0], boxes[f, 2]
            r_first, r_last = max(boxes[f, 1], row_lo), min(boxes[f, 3], row_hi)
            reach = coef[f, 12] if back else dt(np.inf)
            if back:  # hidden where all its tiles are nearer than the face reaches
                nearest_far = np.float32(np.inf)
                for t in range(c0 // TILE, c1 // TILE + 1):
                    nearest_far = min(nearest_far, far_band[t])
                if nearest_far > reach:
                    continue
            ex0, ey0, ez0, ex1, ey1, ez1 = (
                coef[f, 0],
                coef[f, 1],
                coef[f, 2],
                coef[f, 3],
                coef[f, 4],
                coef[f, 5],
            )
            ex2, ey2, ez2 = coef[f, 6], coef[f, 7], coef[f, 8]
            px, py, pz = coef[f, 9], coef[f, 10], coef[f, 11]
            face = np.int32(f)
            for r in range(r_first, r_last + 1):
                y = dt(r + 0.5 - h / 2.0)
                row0 = ey0 * y + ez0
                row1 = ey1 * y + ez1
                row2 = ey2 * y + ez2
                py_y = py * y
                cs, ce = c0, c1
                if c1 - c0 >= 2 * LANES:
                    yd = float(y)
                    lo = max(
                        max(span[f, 0] * yd + span[f, 3], span[f, 1] * yd + span[f, 4]),
                        span[f, 2] * yd + span[f, 5],
                    )
                    hi = min(
                        min(span[f, 6] * yd + span[f, 9], span[f, 7] * yd + span[f, 10]),
                        span[f, 8] * yd + span[f, 11],
                    )
                    if lo > cs:  # also false for NaN: the box stays
                        cs = _ceil(lo) if lo < c1 + 1 else c1 + 1
                    if hi < ce:
                        ce = _floor(hi) if hi > c0 - 1 else c0 - 1
                # unsigned indices: numba's negative-index wraparound would keep the chunk
                # scalar
                i = np.uint64(r - row_lo)
                # the chunk's columns in the box: x ≤ the last one's (xcol grows by exactly 1
                # per column)
                x_last = xcol[max(ce, 0)]
                for start in range(cs, ce + 1, LANES):
                    first = np.uint64(start)
                    # one loop per group: a literal ``ties`` leaves the front faces' loop
                    # without the tie test
                    if back:
                        for j in range(np.uint64(LANES)):
                            c = first + j
                            best[i, c], fid[i, c] = _depth_test(
                                xcol[c], x_last, best[i, c], fid[i, c], row0, row1, row2, ex0,
                                ex1, ex2, px, py_y, pz, inv_lo, inv_hi, face, True,
                            )  # fmt: skip
                    else:
                        for j in range(np.uint64(LANES)):
                            c = first + j
                            best[i, c], fid[i, c] = _depth_test(
                                xcol[c], x_last, best[i, c], fid[i, c], row0, row1, row2, ex0,
                                ex1, ex2, px, py_y, pz, inv_lo, inv_hi, face, False,
                            )  # fmt: skip


@njit(cache=True)
def _zbuffer_workspace(hv, n_faces, w):
    """Work arrays of the z-buffer for F faces and W columns: coef (F,13), span (F,12), boxes
    (F,4), valid (F,), members (4·F,) (see :func:`_setup_view`), the column centers
    (W + LANES,) and the band's inverse depths and face ids (ROWS_PER_BAND, W + LANES)."""
    return (
        np.empty((n_faces, 13), hv.dtype),
        np.empty((n_faces, 12), np.float64),
        np.empty((n_faces, 4), np.int64),
        np.zeros(n_faces, np.int8),
        np.empty(4 * n_faces, np.int64),
        column_centers(w, hv),
        np.empty((ROWS_PER_BAND, w + LANES), np.float32),
        np.empty((ROWS_PER_BAND, w + LANES), np.int32),
    )


@njit(cache=True)
def column_centers(w, dtype_like):
    """(W + LANES,) image-centered x of each column's center, ``c + ½ − W/2``, in dtype_like's
    dtype (the columns past the image pad the z-buffer's last chunk)."""
    dt = dtype_like.dtype.type
    xcol = np.empty(w + LANES, dtype_like.dtype)
    for c in range(w + LANES):
        xcol[c] = dt(c + 0.5 - w / 2.0)
    return xcol


@njit(cache=True)
def zbuffer(hv, faces, resolution, consts):
    """(pixel (N,), face (N,)) int64: the covered pixels' flat indices ``b·H·W + r·W + c`` in
    ascending order and the visible face at each.

    hv: (B,V,3) float homogeneous pixel coordinates (X, Y, w) of the vertices (X/w the
    column, Y/w the row). faces: (F,3) int64. resolution: (2,) int64 (H, W).
    consts: (5,) in hv's dtype: near, far, 1/far, 1/near, and 1 to cull faces seen from
    behind (0 draws both windings).
    """
    n_views, n_faces = hv.shape[0], faces.shape[0]
    h, w = resolution[0], resolution[1]
    n_bands = (h + ROWS_PER_BAND - 1) // ROWS_PER_BAND
    coef, span, boxes, valid, members, xcol, best, fid = _zbuffer_workspace(hv, n_faces, w)
    face_id = np.empty((n_views, h, w), np.int32)
    n_covered = 0
    for v in range(n_views):
        offsets, members = _setup_view(
            hv, faces, v, resolution, consts, coef, span, boxes, valid, members
        )
        for band in range(n_bands):
            _raster_band(band, offsets, members, coef, span, boxes, h, consts, xcol, best, fid)
            row_lo = band * ROWS_PER_BAND
            for r in range(row_lo, min(row_lo + ROWS_PER_BAND, h)):
                for c in range(w):
                    face_id[v, r, c] = fid[r - row_lo, c]
                    n_covered += fid[r - row_lo, c] >= 0
    pixel = np.empty(n_covered, np.int64)
    face = np.empty(n_covered, np.int64)
    k = 0
    for v in range(n_views):
        for r in range(h):
            for c in range(w):
                if face_id[v, r, c] >= 0:
                    pixel[k] = (v * h + r) * w + c
                    face[k] = face_id[v, r, c]
                    k += 1
    return pixel, face
