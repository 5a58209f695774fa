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
- :class:`VertexNormals` — area-weighted unit vertex normals, with a compiled backward.
- :class:`PixelCoordinates` — the vertices' homogeneous pixel coordinates in every view.
- :class:`RenderPass` — the facade's whole render for vertex colors, a texture or a constant
  albedo: rasterization, shading, compositing and antialiasing in one forward kernel, view
  by view and band by band, and one backward kernel, each on a range of views (threads
  take disjoint ranges); no fragment arrays or intermediate images (see the section above
  :func:`_texture_views`).

:func:`zbuffer` follows exactly the coverage and depth rules of the PyTorch path
(``rasterizer._zbuffer``), evaluated in the same floating-point operations in the same
order, so both give the same face ids bit for bit:

- a face's homogeneous edge functions ``D_i = E_i0·x + E_i1·y + E_i2`` (image-centered
  pixel coordinates, ``E_i = h_j × h_k``, oriented by the sign of the determinant) are
  evaluated at pixel centers inside the face's pixel bounding box as
  ``(E_i1·y + E_i2) + E_i0·x``; a pixel is covered iff all three are ≥ 0, so a center on a
  shared edge is covered by both faces (exactly negated values) and the depth test picks one;
- the inverse view depth is the plane ``ΣE_i/|det|`` = P evaluated at the pixel center as
  ``(P_0·x + P_1·y) + P_2``, then tested against [1/far, 1/near]; the nearest face wins,
  compared in float32, ties to the lower face index;
- a row of a face's box is tested :data:`LANES` columns at a time, branch-free (vector
  instructions); rows of boxes wider than two chunks are first narrowed to the columns the
  three edge lines allow, widened by a margin above the rounding error of the edge test,
  which then decides per pixel (each test is monotone along the row, so no covered pixel is
  skipped);
- faces that straddle the eye plane get the whole screen as their box (pixels are still
  tested exactly), faces entirely nearer than ``near`` or farther than ``far``, degenerate
  faces (zero determinant) and faces with non-finite coefficients are dropped; with culling
  on, so are faces in front of the eye that wind clockwise in the image (det > 0).

The kernels are serial; :class:`RenderPass` runs its two kernels, which release the GIL, on
contiguous ranges of views in threads of its own (:func:`view_ranges`). numba's ``prange``
is not used: with its default OpenMP threading layer every parallel region next to
PyTorch's own OpenMP cost about 30 ms of CPU and wall time per call on the development
machine (2 cores, torch at one thread), five times a whole 128² render; the workqueue layer
avoids that, but it is process-wide configuration. Serial kernels also compile in about
half the time. Kernels are compiled once per machine
and dtype into numba's cache (``cache=True``).
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.cpython.unsafe.numbers import trailing_zeros
from numba.extending import intrinsic
from torch import Tensor

from . import buffers

ROWS_PER_BAND = 8
"""Image rows per rasterization task (a task owns its rows: tasks are independent)."""

LANES = 16
"""Columns the z-buffer tests at once, branch-free (two AVX2 or one AVX-512 vector of float32);
its row work arrays have this many columns beyond the image."""

SHADE_LANES = 8
"""Pixels of a run the shading computes at once, branch-free (runs are a few pixels long:
wider chunks waste more lanes than they save)."""

DEPTH_RING_ROWS = 2 * ROWS_PER_BAND
"""Rows of the render's depth ring (image row r at row r & DEPTH_RING_MASK): the pairs of a
band are found once the band below is shaded, so two bands' depths are read at once."""
DEPTH_RING_MASK = DEPTH_RING_ROWS - 1
assert DEPTH_RING_ROWS & DEPTH_RING_MASK == 0, "the ring's rows are indexed by a bit mask"


@njit(cache=True, inline="always")
def _ceil(x):
    """⌈x⌉ as an int for finite |x| < 2⁶³ (numba's math.ceil is a libm call)."""
    i = int(x)
    return i + 1 if x > i else i


@njit(cache=True, inline="always")
def _floor(x):
    """⌊x⌋ as an int for finite |x| < 2⁶³."""
    i = int(x)
    return i - 1 if x < i else i


@intrinsic
def _prefetch(typingctx, arr, row):
    """Hint the CPU to bring row `row` of the C-contiguous array arr into its caches (LLVM's
    prefetch: read, high locality); no effect on values. For gathers whose addresses are known
    a few steps ahead, which the hardware prefetcher does not follow."""
    if not isinstance(arr, types.Array) or not isinstance(row, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        arr_type = signature.args[0]
        array = context.make_array(arr_type)(context, builder, args[0])
        index = context.cast(builder, args[1], signature.args[1], types.intp)
        zero = context.get_constant(types.intp, 0)
        ptr = cgutils.get_item_pointer2(
            context, builder, array.data, cgutils.unpack_tuple(builder, array.shape),
            cgutils.unpack_tuple(builder, array.strides), arr_type.layout,
            [index] + [zero] * (arr_type.ndim - 1), wraparound=False, boundscheck=False,
        )  # fmt: skip
        byte_ptr = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fn_type = ir.FunctionType(ir.VoidType(), [byte_ptr, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fn_type, "llvm.prefetch.p0i8")
        builder.call(fn, [builder.bitcast(ptr, byte_ptr), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()

    return types.void(arr, row), codegen


@intrinsic
def _max_no_nan(typingctx, a, b):
    """max(a, b) of two floats of one type that are not NaN (LLVM's maxnum with the no-NaN
    flag: one max instruction, where a select of a loaded value may become a masked store
    and NumPy's fmax adds its NaN tests)."""
    if not isinstance(a, types.Float) or a != b:
        return None

    def codegen(context, builder, signature, args):
        ty = context.get_value_type(signature.args[0])
        fn_type = ir.FunctionType(ty, [ty, ty])
        name = "llvm.maxnum.f32" if signature.args[0] == types.float32 else "llvm.maxnum.f64"
        fn = cgutils.get_or_insert_function(builder.module, fn_type, name)
        return builder.call(fn, list(args), fastmath=("nnan",))

    return a(a, b), codegen


FRONT, BACK = 1, 2
"""States of a set-up face besides 0 (draws nothing): seen from the front (or across the eye
plane), or from behind in front of the eye."""

TILE = 16
"""Columns per tile of the z-buffer's occlusion bound for faces seen from behind."""

SETUP_CHUNK = 256
"""Faces the set-up gathers and then sets up at once (:func:`_setup_faces`)."""
SETUP_ROWS = 27
"""Values per face in the set-up's work array: 9 corner coordinates, 13 coef, 4 box, valid."""

PAIRS_AHEAD = 4
"""Silhouette pairs ahead whose image gradient the render's backward prefetches."""

RUNS_AHEAD = 16
"""Entries (runs, silhouette corrections) ahead, in face order, whose image gradient the
render's backward prefetches: a face's runs are a few pixels each, so fewer entries ahead
than this are not enough time for the gradient's rows to arrive from the last-level cache
(at 10k faces 512², 4 entries ahead left the backward about 0.15 ms per frame slower)."""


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


@njit(cache=True, inline="always")
def _adjacent_alike(fa, fb, topology, orient):
    """Whether faces fa and fb (≥ 0) share an edge and wind the same way (orient of one view);
    without branches (see the note above :func:`_lerp`)."""
    shared = (topology[fa, 0] == fb) | (topology[fa, 1] == fb) | (topology[fa, 2] == fb)
    return shared & (orient[fa] == orient[fb])


@njit(cache=True)
def _face_orientation(proj, cw, faces, orient, front):
    """Fill orient (F,) with each face's winding in a view's image (+1, −1, 0 degenerate) and
    front (F,) with whether all its corners are in front of the eye; proj (V,2) the view's
    projected vertices in pixels, cw (V,) their clip w."""
    for f in range(faces.shape[0]):
        k0, k1, k2 = faces[f, 0], faces[f, 1], faces[f, 2]
        d1x, d1y = proj[k1, 0] - proj[k0, 0], proj[k1, 1] - proj[k0, 1]
        d2x, d2y = proj[k2, 0] - proj[k0, 0], proj[k2, 1] - proj[k0, 1]
        cross = d1x * d2y - d1y * d2x
        orient[f] = 1.0 if cross > 0 else (-1.0 if cross < 0 else 0.0)
        front[f] = cw[k0] > 0 and cw[k1] > 0 and cw[k2] > 0


# pixels farther than this (in pixels, beyond one) from every silhouette edge are not
# scanned for pairs: well above the rounding of the walk's crossings
MARK_MARGIN = 0.05
# edges with an end farther than this from the image origin (in pixels) mark their whole
# box: the rounding of the walk's crossings grows with the coordinates (float32: about
# 6e-8 of them, so the margin holds to about 1e5 pixels)
FAR_EDGE = 1e5


@njit(cache=True, inline="always")
def _mark_row_span(mask, r, x_lo, x_hi, w):
    """Mark in mask (:func:`_pair_mask`) row r the columns whose centers lie in [x_lo, x_hi]
    (clamped to the row), and their words of 8 columns in the row's index."""
    lo, hi = max(_ceil(x_lo - 0.5), 0), min(_floor(x_hi - 0.5), w - 1)
    for c in range(lo, hi + 1):
        mask[r, c] = 1
    index = (w + 7) // 8 * 8  # the row's index: bit k of its bytes for word k
    for word in range(lo // 8, hi // 8 + 1):
        mask[r, index + word // 8] |= np.uint8(1 << (word % 8))


@njit(cache=True)
def _mark_silhouettes(proj, faces, topology, orient, front, mask, w):
    """Mark in mask (:func:`_pair_mask`, via :func:`_mark_row_span`) the pixels of an (H, W)
    image whose center is within (Chebyshev) distance 1 + MARK_MARGIN of a silhouette edge
    of its view (proj (V,2) its projected vertices): an edge of a face in front of the eye
    whose neighbor across it is missing, not in front, or winds the other way (orient, front
    of :func:`_face_orientation`) — the only edges where :func:`_view_pairs`' walk leaves the
    surface. A pair's segment crosses such an edge within one pixel of both its centers, so
    the pairs of unmarked pixels blend nothing. Edges with an end past :data:`FAR_EDGE` mark
    their whole box (clipped to the image).
    """
    h = mask.shape[0]
    reach = 1.0 + MARK_MARGIN
    for f in range(faces.shape[0]):
        if not front[f] or orient[f] == 0:
            continue  # no walk starts or goes on here
        for i in range(3):
            nb = topology[f, i]
            if nb >= 0 and front[nb] and orient[nb] == orient[f]:
                continue
            ka, kb = faces[f, (i + 1) % 3], faces[f, (i + 2) % 3]
            ax, ay = float(proj[ka, 0]), float(proj[ka, 1])
            bx, by = float(proj[kb, 0]), float(proj[kb, 1])
            if not (
                math.isfinite(ax) and math.isfinite(ay) and math.isfinite(bx) and math.isfinite(by)
            ):
                continue  # its walks meet NaN and end without a pair
            if ay > by:
                ax, ay, bx, by = bx, by, ax, ay
            far = max(max(abs(ax), abs(bx)), max(abs(ay), abs(by))) > FAR_EDGE
            # clamped before rounding: an edge to a vertex far off screen (a corner near the
            # eye plane) has coordinates past the integers'
            r_lo = max(_ceil(max(ay - reach - 0.5, -1.0)), 0)
            r_hi = min(_floor(min(by + reach - 0.5, float(h))), h - 1)
            for r in range(r_lo, r_hi + 1):
                # the edge's x over the rows y ∈ [center − reach, center + reach] ∩ [ay, by]
                y0 = max(r + 0.5 - reach, ay)
                y1 = min(r + 0.5 + reach, by)
                if far or by - ay <= 1e-6 * (abs(ay) + abs(by) + 1.0):
                    x0, x1 = ax, bx  # far or flat: the whole edge's columns
                else:
                    slope = (bx - ax) / (by - ay)
                    x0, x1 = ax + (y0 - ay) * slope, ax + (y1 - ay) * slope
                x_lo = max(min(x0, x1) - reach, -1.0)
                x_hi = min(max(x0, x1) + reach, float(w) + 1.0)
                _mark_row_span(mask, r, x_lo, x_hi, w)


@njit(cache=True)
def _pair_mask(h, w):
    """The zero mask of :func:`_view_pairs` for (H, W) images, (H, W8 + 8·S) uint8 with W8 the
    width rounded up to 8: per row a byte per column (1: marked), then an index of S uint64
    with a bit per word of 8 columns (1: the word may hold marks), so that a scan of the
    marks skips the unmarked words without reading them."""
    n_words = (w + 7) // 8
    return np.zeros((h, 8 * n_words + 8 * ((n_words + 63) // 64)), np.uint8)


@njit(cache=True)
def _pair_rows(
    v, face_id, depth, depth_mask, proj, faces, topology, orient, front, max_walk, pairs, n, mask,
    r_lo, r_hi,
):  # fmt: skip
    """The pairs of :func:`_view_pairs` whose first pixel is in rows r_lo to r_hi − 1 (the
    rows' horizontal pairs, then their vertical ones, whose second pixel is in the row below),
    appended to pairs from row n, growing it when full; returns (pairs, new n). Their marks in
    mask (:func:`_mark_silhouettes`) are cleared. Image row r's depths are row
    ``r & depth_mask`` of depth: −1 for the view's whole (H,W) depth image, 2^k − 1 for a ring
    of 2^k rows that holds rows r_lo to r_hi."""
    h, w = face_id.shape
    n_verts = proj.shape[0]
    dt = proj.dtype.type
    half = dt(0.5)
    words = mask.reshape(-1).view(np.uint64)
    row_words = mask.shape[1] // 8
    n_words = (w + 7) // 8  # a row's words of marks, then its index (:func:`_pair_mask`)
    for axis in range(2):
        for r in range(r_lo, r_hi):
            for k in range(row_words - n_words):
                index = r * row_words + n_words + k
                bits = words[index]
                if axis == 1:
                    words[index] = 0
                while bits != 0:
                    word = 64 * k + trailing_zeros(bits)
                    bits &= bits - np.uint64(1)
                    for c in range(8 * word, min(8 * word + 8, w)):
                        if mask[r, c] == 0:
                            continue
                        if axis == 1:
                            mask[r, c] = 0  # both scans done: leave the mask clear
                        r2, c2 = r + axis, c + 1 - axis
                        if r2 == h or c2 == w:
                            continue
                        fa, fb = face_id[r, c], face_id[r2, c2]
                        if fa == fb or (
                            fa >= 0 and fb >= 0 and _adjacent_alike(fa, fb, topology, orient)
                        ):
                            continue
                        p_a, p_b = r * w + c, r2 * w + c2
                        if depth[r & depth_mask, c] <= depth[r2 & depth_mask, c2]:
                            p_in, p_out = p_a, p_b
                        else:
                            p_in, p_out = p_b, p_a
                        # the walk: from p_in's face across shared edges along the segment between
                        # the two centers; (face, edge) where it leaves the surface, or none when it
                        # ends on the surface or reaches p_out's face first (in this body, not a
                        # helper: a call costs reference counting of its array arguments)
                        r_in, c_in = p_in // w, p_in % w
                        r_out, c_out = p_out // w, p_out % w
                        f_out = face_id[r_out, c_out]
                        cur = face_id[r_in, c_in]
                        face = edge = -1
                        if cur < 0 or not front[cur]:
                            continue
                        ax, ay = dt(c_in) + half, dt(r_in) + half
                        bx, by = dt(c_out) + half, dt(r_out) + half
                        for _ in range(max_walk):
                            s = orient[cur]
                            t_exit = np.inf
                            leave = 0
                            for i in range(3):
                                ka, kb = faces[cur, (i + 1) % 3], faces[cur, (i + 2) % 3]
                                vax, vay = proj[ka, 0], proj[ka, 1]
                                dx, dy = proj[kb, 0] - vax, proj[kb, 1] - vay
                                e0 = s * (dx * (ay - vay) - dy * (ax - vax))
                                e1 = s * (dx * (by - vay) - dy * (bx - vax))
                                t_x = e0 / (e0 - e1) if e1 < e0 else np.inf
                                if math.isnan(t_x):
                                    t_exit = np.nan
                                    break
                                if t_x < t_exit:
                                    t_exit, leave = t_x, i
                            if not t_exit <= 1.0:
                                break  # the segment ends on this face (or NaN)
                            nb = topology[cur, leave]
                            if not (nb >= 0 and orient[nb] == orient[cur] and front[nb]):
                                face, edge = cur, leave
                                break
                            if nb == f_out:
                                break
                            cur = nb
                        if face < 0:
                            continue
                        ka, kb = faces[face, (edge + 1) % 3], faces[face, (edge + 2) % 3]
                        dx = proj[kb, 0] - proj[ka, 0]
                        dy = proj[kb, 1] - proj[ka, 1]
                        if (abs(dy) >= abs(dx)) != (axis == 0):
                            continue
                        if n == pairs.shape[0]:
                            grown = np.empty((2 * n + 256, 4), np.int64)
                            grown[:n] = pairs[:n]
                            pairs = grown
                        pairs[n, 0], pairs[n, 1] = v * h * w + p_in, v * h * w + p_out
                        pairs[n, 2], pairs[n, 3] = v * n_verts + ka, v * n_verts + kb
                        n += 1
    return pairs, n


@njit(cache=True)
def _view_pairs(v, face_id, depth, proj, faces, topology, orient, front, max_walk, pairs, n, mask):
    """Append the blended silhouette pairs of view v to pairs (cap,4) int64 from row n, growing
    it when full; returns (pairs, new n). Rows: (p_in, p_out, a, b), flat pixel indices
    (v·H·W + r·W + c) of the nearer and the farther pixel and the rows (v·V + vertex) of the
    silhouette edge's ends in the views' projected vertices (B,V,2) flattened.

    face_id (H,W) (−1 empty), depth (H,W) (view depth, inf where empty) and proj (V,2) (the
    projected vertices in pixels) of the view. Same rules as the PyTorch ``antialias``:
    pairs of horizontally or vertically adjacent pixels showing faces that are not alike
    neighbors, whose segment between the pixel centers leaves the surface of the nearer
    pixel's face (followed across shared edges of alike faces, at most max_walk) before it
    reaches the farther pixel's face; horizontal pairs keep steep edges, vertical pairs flat
    ones. orient, front (F,): of view v (:func:`_face_orientation`). Only pairs whose first
    pixel is near a silhouette edge are tested (:func:`_mark_silhouettes`); mask
    (:func:`_pair_mask`) comes and is left all zero, its rows' indexes too. The pairs come
    in :func:`_pair_rows`' order for all rows at once.
    """
    _mark_silhouettes(proj, faces, topology, orient, front, mask, face_id.shape[1])
    return _pair_rows(
        v, face_id, depth, -1, proj, faces, topology, orient, front, max_walk, pairs, n, mask, 0,
        face_id.shape[0],
    )  # fmt: skip


@njit(cache=True)
def silhouette_pairs(face_id, depth, proj, cw, faces, topology, max_walk):
    """(M,4) int64 rows (p_in, p_out, a, b) of the pixel pairs that :func:`antialias_apply`
    blends, view after view (:func:`_view_pairs`).

    face_id: (B,H,W) int64 (−1 empty); depth: (B,H,W) view depth (inf where empty);
    proj: (B,V,2) projected vertices in pixels; cw: (B,V) clip w; faces, topology: (F,3).
    """
    n_faces = faces.shape[0]
    orient = np.zeros(n_faces, proj.dtype)
    front = np.zeros(n_faces, np.bool_)
    pairs = np.empty((1024, 4), np.int64)
    n = 0
    mask = _pair_mask(face_id.shape[1], face_id.shape[2])
    for v in range(face_id.shape[0]):
        _face_orientation(proj[v], cw[v], faces, orient, front)
        pairs, n = _view_pairs(
            v, face_id[v], depth[v], proj[v], faces, topology, orient, front, max_walk, pairs, n,
            mask,
        )  # fmt: skip
    return pairs[:n].copy()


@njit(cache=True, inline="always")
def _crossing(proj, pairs, k, w, hw, row0):
    """For pair k: t, its unclamped value, e_in, e_out and the segment/edge geometry
    (:func:`_crossing_at`), the edge's ends read from proj (N,2) at the pairs' vertex rows
    less row0 (0 for the views' projected vertices (B·V,2) flattened)."""
    a, b = pairs[k, 2] - row0, pairs[k, 3] - row0
    return _crossing_at(pairs, k, w, hw, proj[a, 0], proj[a, 1], proj[b, 0], proj[b, 1])


@njit(cache=True, inline="always")
def _crossing_at(pairs, k, w, hw, vax, vay, vbx, vby):
    """For pair k, whose silhouette edge runs from (vax, vay) to (vbx, vby) in pixels: where
    it crosses the segment between the pair's pixel centers, t (clamped to [0, 1]), its
    unclamped value, the edge functions e_in and e_out at the two centers and the geometry
    that :func:`_crossing_grad` takes."""
    dt = type(vax)
    p_in, p_out = pairs[k, 0], pairs[k, 1]
    rem_in, rem_out = p_in % hw, p_out % hw
    cix, ciy = dt(rem_in % w) + dt(0.5), dt(rem_in // w) + dt(0.5)
    cox, coy = dt(rem_out % w) + dt(0.5), dt(rem_out // w) + dt(0.5)
    dx, dy = vbx - vax, vby - vay
    e_i = dx * (ciy - vay) - dy * (cix - vax)
    e_o = dx * (coy - vay) - dy * (cox - vax)
    raw = e_i / (e_i - e_o)
    t = min(max(raw, dt(0.0)), dt(1.0))
    return t, raw, e_i, e_o, cix, ciy, cox, coy, vax, vay, dx, dy


@njit(cache=True, inline="always")
def _crossing_grad(g_t, e_i, e_o, cix, ciy, cox, coy, vax, vay, dx, dy):
    """The gradient of the crossing t (given g_t) w.r.t. the silhouette edge's two projected
    ends a and b: (a_x, a_y, b_x, b_y). t = e_i / (e_i − e_o), e = d × (c − v_a) with
    d = v_b − v_a (the values of :func:`_crossing`)."""
    den = e_i - e_o
    g_ei = g_t * -e_o / (den * den)
    g_eo = g_t * e_i / (den * den)
    g_dx = g_ei * (ciy - vay) + g_eo * (coy - vay)
    g_dy = -(g_ei * (cix - vax) + g_eo * (cox - vax))
    return (g_ei + g_eo) * dy - g_dx, -(g_ei + g_eo) * dx - g_dy, g_dx, g_dy


@njit(cache=True)
def antialias_apply(color, proj, pairs, resolution, out):
    """Add to out (P,C) (a copy of color (P,C), P = B·H·W) the coverage blends of the pairs (M,4).

    The far pixel gains (t − ½) of the near color when the edge crosses the segment at
    t > ½, else the near pixel gains (½ − t) of the far color (from the unblended colors).
    """
    w, hw = resolution[1], resolution[0] * resolution[1]
    half = proj.dtype.type(0.5)
    for k in range(pairs.shape[0]):
        t = _crossing(proj, pairs, k, w, hw, 0)[0]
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
        t, raw, e_i, e_o, cix, ciy, cox, coy, vax, vay, dx, dy = _crossing(proj, pairs, k, w, hw, 0)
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
        gax, gay, gbx, gby = _crossing_grad(g_t, e_i, e_o, cix, ciy, cox, coy, vax, vay, dx, dy)
        a, b = pairs[k, 2], pairs[k, 3]
        grad_proj[a, 0] += gax
        grad_proj[a, 1] += gay
        grad_proj[b, 0] += gbx
        grad_proj[b, 1] += gby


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
    their derivatives per pixel right (u, v) and down (u, v), as ``rasterizer.texture`` with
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
    ``rasterizer.texture``: level log2 of the larger screen footprint in level-0 texels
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
    (wrap: repeat), as ``rasterizer.texture``: (fx, fy, the texel rows at (x0,y0), (x1,y0),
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


class Shade(torch.autograd.Function):
    """Interpolation of normals and albedo, normalization and shading of fragments in one
    compiled pass (CPU), as the facade's PyTorch path computes them.

    ``Shade.apply(bary, normals, colors, albedo, points, light, faces, face, pixel, eye,
    consts, hw)`` with bary (N,3), normals (B|1,V,3), colors (B|1,V,3) or (0,V,3), albedo
    (N,3) or (0,3), light (B|1,3) (autograd on these five), points (B|1,V,3) and eye (B,3)
    (only for the facing test: no gradient), faces (F,3), face and pixel (N,) long, consts
    (3,) float64: mode, gray, ambient, and hw the pixels per view (see
    :func:`_shade_fragments`) → color (N,3), unit normal (N,3).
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
        none3 = np.empty((0, 3), arrays[0].dtype)
        none_v = np.empty((0, 0, 3), arrays[0].dtype)
        _shade_fragments(
            arrays[0], *(t.numpy() for t in index), hw, *arrays[1:], color.numpy(),
            normal.numpy(), none3, none3, none3, none_v, none_v, none3, none3,
        )  # fmt: skip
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
        # the vertex tables and the light always get a gradient table (dropped when not
        # wanted): the kernel has no branch per table
        grads = [torch.zeros_like(t) for t in (normals, colors)]
        grads.append(torch.empty_like(albedo) if need[3] else albedo.new_empty((0, 3)))
        grads.append(torch.zeros_like(light))
        none3 = np.empty((0, 3), bary.numpy().dtype)
        _shade_fragments(
            bary.numpy(), faces.numpy(), face.numpy(), pixel.numpy(), ctx.hw,
            *(t.numpy() for t in tables), none3, none3, g_c.numpy(), g_n.numpy(),
            grad_bary.numpy(), *(g.numpy() for g in grads),
        )  # fmt: skip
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


@njit(cache=True, inline="always")
def _face_edges(vertices, b, k0, k1, k2):
    """The edge vectors v1 − v0 (3) and v2 − v0 (3) of a face of mesh b of vertices (B,V,3)."""
    return (
        vertices[b, k1, 0] - vertices[b, k0, 0],
        vertices[b, k1, 1] - vertices[b, k0, 1],
        vertices[b, k1, 2] - vertices[b, k0, 2],
        vertices[b, k2, 0] - vertices[b, k0, 0],
        vertices[b, k2, 1] - vertices[b, k0, 1],
        vertices[b, k2, 2] - vertices[b, k0, 2],
    )


@njit(cache=True)
def _vertex_normals_forward(vertices, faces, acc, normals):
    """acc (B,V,3) (zero-filled): Σ over the faces at each vertex of the face's cross product
    (v1 − v0) × (v2 − v0) (length 2·area: area weighting); normals (B,V,3): acc normalized as
    normalize(eps=1e-20)."""
    for b in range(vertices.shape[0]):
        for f in range(faces.shape[0]):
            k0, k1, k2 = faces[f, 0], faces[f, 1], faces[f, 2]
            ax, ay, az, bx, by, bz = _face_edges(vertices, b, k0, k1, k2)
            nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
            for k in (k0, k1, k2):
                acc[b, k, 0] += nx
                acc[b, k, 1] += ny
                acc[b, k, 2] += nz
        for i in range(vertices.shape[1]):
            ux, uy, uz, _, _ = _unit(acc[b, i, 0], acc[b, i, 1], acc[b, i, 2])
            normals[b, i, 0], normals[b, i, 1], normals[b, i, 2] = ux, uy, uz


@njit(cache=True)
def _vertex_normals_backward(vertices, faces, acc, normals, grad_normals, grad_vertices):
    """Accumulate into grad_vertices (B,V,3) the gradient of :func:`_vertex_normals_forward`'s
    normals for grad_normals (B,V,3)."""
    dt = vertices.dtype.type
    grad_acc = np.empty(acc.shape[1:], acc.dtype)
    for b in range(vertices.shape[0]):
        for i in range(vertices.shape[1]):
            nx, ny, nz = normals[b, i, 0], normals[b, i, 1], normals[b, i, 2]
            gx, gy, gz = grad_normals[b, i, 0], grad_normals[b, i, 1], grad_normals[b, i, 2]
            length = math.sqrt(acc[b, i, 0] ** 2 + acc[b, i, 1] ** 2 + acc[b, i, 2] ** 2)
            m = max(length, dt(1e-20))
            dot = nx * gx + ny * gy + nz * gz if length >= dt(1e-20) else dt(0.0)
            grad_acc[i, 0], grad_acc[i, 1] = (gx - nx * dot) / m, (gy - ny * dot) / m
            grad_acc[i, 2] = (gz - nz * dot) / m
        for f in range(faces.shape[0]):
            k0, k1, k2 = faces[f, 0], faces[f, 1], faces[f, 2]
            gx = grad_acc[k0, 0] + grad_acc[k1, 0] + grad_acc[k2, 0]
            gy = grad_acc[k0, 1] + grad_acc[k1, 1] + grad_acc[k2, 1]
            gz = grad_acc[k0, 2] + grad_acc[k1, 2] + grad_acc[k2, 2]
            ax, ay, az, bx, by, bz = _face_edges(vertices, b, k0, k1, k2)
            # d(a × b)·g = (b × g)·da + (g × a)·db
            gax, gay, gaz = by * gz - bz * gy, bz * gx - bx * gz, bx * gy - by * gx
            gbx, gby, gbz = gy * az - gz * ay, gz * ax - gx * az, gx * ay - gy * ax
            grad_vertices[b, k1, 0] += gax
            grad_vertices[b, k1, 1] += gay
            grad_vertices[b, k1, 2] += gaz
            grad_vertices[b, k2, 0] += gbx
            grad_vertices[b, k2, 1] += gby
            grad_vertices[b, k2, 2] += gbz
            grad_vertices[b, k0, 0] -= gax + gbx
            grad_vertices[b, k0, 1] -= gay + gby
            grad_vertices[b, k0, 2] -= gaz + gbz


class VertexNormals(torch.autograd.Function):
    """Area-weighted unit vertex normals in compiled kernels (CPU), as
    :func:`.shading.vertex_normals`: ``VertexNormals.apply(vertices (B,V,3), faces (F,3))``
    → (B,V,3), zero where no face is; differentiable w.r.t. vertices."""

    @staticmethod
    def forward(ctx, vertices: Tensor, faces: Tensor):
        v = vertices.detach().contiguous()
        f = faces.contiguous()
        acc = torch.zeros_like(v)
        normals = torch.empty_like(v)
        _vertex_normals_forward(v.numpy(), f.numpy(), acc.numpy(), normals.numpy())
        ctx.save_for_backward(v, f, acc, normals)
        return normals

    @staticmethod
    def backward(ctx, grad_normals: Tensor):
        v, f, acc, normals = ctx.saved_tensors
        grad = torch.zeros_like(v)
        g = grad_normals.contiguous().to(v.dtype)
        _vertex_normals_backward(
            v.numpy(), f.numpy(), acc.numpy(), normals.numpy(), g.numpy(), grad.numpy()
        )
        return grad, None


@njit(cache=True)
def _pixel_coordinates_forward(vertices, matrix, hv):
    """hv (B,V,3) = [x, y, z, 1]·matrix[b] for each vertex (x, y, z) of view b's mesh:
    vertices (B|1,V,3) (one mesh for all views, or one per view), matrix (B,4,3)."""
    last = vertices.shape[0] - 1
    for b in range(hv.shape[0]):
        t = min(b, last)
        m00, m01, m02 = matrix[b, 0, 0], matrix[b, 0, 1], matrix[b, 0, 2]
        m10, m11, m12 = matrix[b, 1, 0], matrix[b, 1, 1], matrix[b, 1, 2]
        m20, m21, m22 = matrix[b, 2, 0], matrix[b, 2, 1], matrix[b, 2, 2]
        m30, m31, m32 = matrix[b, 3, 0], matrix[b, 3, 1], matrix[b, 3, 2]
        for i in range(hv.shape[1]):
            x, y, z = vertices[t, i, 0], vertices[t, i, 1], vertices[t, i, 2]
            hv[b, i, 0] = x * m00 + y * m10 + z * m20 + m30
            hv[b, i, 1] = x * m01 + y * m11 + z * m21 + m31
            hv[b, i, 2] = x * m02 + y * m12 + z * m22 + m32


@njit(cache=True)
def _pixel_coordinates_backward(vertices, matrix, grad_hv, grad_vertices, grad_matrix):
    """Accumulate the gradients of :func:`_pixel_coordinates_forward` for grad_hv (B,V,3)
    into grad_vertices (like vertices: summed over the views when one mesh serves all) and,
    unless it has no rows, grad_matrix (B,4,3)."""
    last = vertices.shape[0] - 1
    want_matrix = grad_matrix.shape[0] > 0
    for b in range(grad_hv.shape[0]):
        t = min(b, last)
        m00, m01, m02 = matrix[b, 0, 0], matrix[b, 0, 1], matrix[b, 0, 2]
        m10, m11, m12 = matrix[b, 1, 0], matrix[b, 1, 1], matrix[b, 1, 2]
        m20, m21, m22 = matrix[b, 2, 0], matrix[b, 2, 1], matrix[b, 2, 2]
        for i in range(grad_hv.shape[1]):
            g0, g1, g2 = grad_hv[b, i, 0], grad_hv[b, i, 1], grad_hv[b, i, 2]
            grad_vertices[t, i, 0] += g0 * m00 + g1 * m01 + g2 * m02
            grad_vertices[t, i, 1] += g0 * m10 + g1 * m11 + g2 * m12
            grad_vertices[t, i, 2] += g0 * m20 + g1 * m21 + g2 * m22
        if want_matrix:
            for i in range(grad_hv.shape[1]):
                x, y, z = vertices[t, i, 0], vertices[t, i, 1], vertices[t, i, 2]
                for j in range(3):
                    g = grad_hv[b, i, j]
                    grad_matrix[b, 0, j] += x * g
                    grad_matrix[b, 1, j] += y * g
                    grad_matrix[b, 2, j] += z * g
                    grad_matrix[b, 3, j] += g


class PixelCoordinates(torch.autograd.Function):
    """Homogeneous pixel coordinates of the vertices in one pass (CPU):
    ``PixelCoordinates.apply(vertices (B|1,V,3), matrix (B,4,3))`` → (B,V,3), view b's row
    ``[x, y, z, 1]·matrix[b]`` (matrix: ``rasterizer.pixel_transform`` of the cameras).
    Differentiable w.r.t. both; a mesh shared by the views gets its gradient summed over
    them without a (B,V,3) intermediate."""

    @staticmethod
    def forward(ctx, vertices: Tensor, matrix: Tensor):
        v = vertices.detach().contiguous()
        m = matrix.detach().contiguous()
        hv = v.new_empty((m.shape[0], v.shape[1], 3))
        _pixel_coordinates_forward(v.numpy(), m.numpy(), hv.numpy())
        ctx.save_for_backward(v, m)
        return hv

    @staticmethod
    def backward(ctx, grad_hv: Tensor):
        v, m = ctx.saved_tensors
        need_vertices, need_matrix = ctx.needs_input_grad
        grad_v = torch.zeros_like(v)
        grad_m = torch.zeros_like(m) if need_matrix else m.new_empty((0, 4, 3))
        _pixel_coordinates_backward(
            v.numpy(), m.numpy(), grad_hv.contiguous().to(v.dtype).numpy(), grad_v.numpy(),
            grad_m.numpy(),
        )  # fmt: skip
        return (grad_v if need_vertices else None), (grad_m if need_matrix else None)


# The one-pass render of the facade (RenderPass). It lives in this file with the helpers it
# inlines: numba's cache of a function is invalidated only by changes to its own file. Its
# kernels use IEEE division (error_model="numpy") instead of a zero check per division:
# degenerate faces never reach the per-pixel code (the face set-up drops them). The shading
# kernel (:func:`_shade_band`) and the backward kernel may also fuse multiply-adds (fastmath
# "contract"; the backward also reassociates its sums). numba compiles the njit functions a
# kernel calls with the kernel's fastmath flags and keeps that build as theirs, so those two
# call only inlined helpers: a z-buffer or antialias kernel built that way would round
# differently from the PyTorch path.
#
# The facade's whole render pass on CPU as two compiled kernels (numba): :class:`RenderPass`.
#
# The fragment path (:func:`.rasterizer.rasterize`, then shading, compositing and
# :func:`.rasterizer.antialias`, each a kernel of :mod:`.cpu_kernels` with its own
# full-image inputs and outputs) stores every covered pixel's face, barycentrics and
# color in arrays of all B views, and writes and reads whole images between the steps.
# Here one forward kernel walks view by view and band by band (``ROWS_PER_BAND`` rows):
#
# 1. z-buffer of the band (:func:`.cpu_kernels._raster_band`, the same coverage and depth
#    rules, so the same face ids bit for bit);
# 2. the band's shading (:func:`_shade_band`), run by run (the pixels of a row showing one
#    face: :func:`_run_start`, :func:`_plane3`), :data:`SHADE_LANES` pixels at a time
#    (:func:`_run_pixel`, :func:`_shade_color`), written straight into the (B,H,W,3) color and
#    (B,H,W,1) alpha images, or the background where no face is;
# 3. per view: the silhouette pairs (:func:`.cpu_kernels._view_pairs`) and the analytic
#    blend across them, in place.
#
# What backward needs is the int32 face-id image, the blended pairs and the unblended colors
# of their two pixels. The backward kernel takes each view's covered pixels face by face:
# it lists the view's runs (and the silhouette corrections), groups them by face, gathers a
# face's pixels into flat buffers and recomputes their shading in one branch-free loop
# (vector instructions across the face's pixels), pushing the image gradient through it.
# A face's share reduces to a few sums over its pixels (:func:`_face_sums`), which pass to
# its corners' attributes and positions once (:func:`_scatter_face_plane`,
# :func:`_face_bary_backward`: the edge functions are linear in the pixel's column and
# row); the blend's gradient is routed the same way to the pixels of each pair, and
# through the edge crossing to the projected silhouette vertices.
# Images and gradients equal the fragment path's (to rounding: sums are taken in another
# order), which the tests check against the PyTorch reference.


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
    pairs (≥M,4) int64 (rows as :func:`.cpu_kernels._view_pairs`, view after view), the
    unblended colors of their near and far pixels (≥M,2,4) and M: the arrays' first M rows
    (the rest is unused capacity, not copied away). It writes only those views' images and
    runs without the GIL, so threads may render disjoint view ranges at once.

    hv (B,V,3) homogeneous pixel coordinates; faces, topology (F,3) int64; resolution (2,)
    int64 (H, W); consts (5,) near, far, 1/far, 1/near, cull; normals, points (B|1,V,3); colors
    (B|1,V,3) vertex colors or (0,V,3) for the constant gray; eye (B,3); light (B|1,3);
    shade (3,) float64: mode, gray, ambient (:func:`.cpu_kernels._shade_color`); background
    (B,H,W,3); antialias: whether to blend silhouettes. A texture, when uv_faces (F,3) has
    rows, gives the albedo: uvs (T,2), texels (R,3) and levels (L,3) of
    ``rasterizer.mip_levels`` with R/Σ level sizes views, tex_size (2,) level 0's (W, H).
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


def view_ranges(n_views: int, threads: int) -> list[tuple[int, int]]:
    """Contiguous ranges (lo, hi) of n_views views for at most ``threads`` threads, as even as
    they can be (one range for one thread or one view)."""
    n = max(1, min(threads, n_views))
    cuts = [round(i * n_views / n) for i in range(n + 1)]
    return [(cuts[i], cuts[i + 1]) for i in range(n)]


def _run_ranges(kernel, ranges, args):
    """kernel(*args, lo, hi) for each view range, in threads when there are several (the
    kernels run without the GIL); their results in the ranges' order."""
    if len(ranges) == 1:
        return [kernel(*args(0), *ranges[0])]
    with ThreadPoolExecutor(len(ranges)) as pool:
        jobs = [pool.submit(kernel, *args(i), lo, hi) for i, (lo, hi) in enumerate(ranges)]
        return [job.result() for job in jobs]


class RenderPass(torch.autograd.Function):
    """Rasterize, shade, composite and antialias B views in one compiled pass (CPU).

    ``RenderPass.apply(hv, normals, colors, light, background, texels, faces, topology,
    points, eye, uvs, uv_faces, levels, tex_size, consts, shade, resolution, antialias,
    max_walk)`` with hv (B,V,3) homogeneous pixel coordinates, normals (B|1,V,3), colors
    (B|1,V,3) vertex colors or (0,V,3), light (B|1,3) unit directions toward the light,
    background (B,H,W,3) (may be broadcast), texels (R,3) the flattened mip pyramid of a
    texture or (0,3) — autograd on these six —, faces and topology (F,3) long, points
    (B|1,V,3) and eye (B,3) (the facing test), uvs (T,2) and uv_faces (F,3) long (0 rows:
    no texture), levels (L,3) long and tex_size (2,) (W, H) of ``rasterizer.mip_levels``,
    consts (5,) near, far, 1/far, 1/near, cull, shade (3,) float64 mode, gray, ambient,
    resolution (H, W), antialias, max_walk, pool (a :class:`.buffers.RenderBuffers` for the
    images, or None), threads (the views are split into this many contiguous ranges, each
    rendered by a thread of its own, forward and backward) → rgb (B,H,W,3), alpha
    (B,H,W,1), face_id (B,H,W) int32 (not differentiable). The albedo: vertex colors, else
    the texture, else the constant gray. The images do not depend on the threads; the
    gradients of tables shared by views (one row, and the texels) are summed over the
    threads, so they may differ in the last bits.
    """

    @staticmethod
    def forward(
        ctx, hv, normals, colors, light, background, texels, faces, topology, points, eye, uvs,
        uv_faces, levels, tex_size, consts, shade, resolution, antialias, max_walk, pool,
        threads,
    ):  # fmt: skip
        dt = hv.dtype
        b = hv.shape[0]
        h, w = resolution
        tables = [
            t.detach().contiguous().to(dt)
            for t in (hv, normals, colors, points, eye, light, texels, uvs, tex_size)
        ]
        index = [t.contiguous() for t in (faces, topology, uv_faces, levels)]
        # images of a batch are large: from the caller's pool (no fresh pages to zero), or
        # fresh on huge pages (they fault 512× less often)
        new = buffers.empty if pool is None else pool.empty
        rgb = new((b * h * w, 3), dt)
        alpha = new((b * h * w,), dt)
        face_id = new((b, h, w), torch.int32)
        res = np.array([h, w], dtype=np.int64)
        hv_n, normals_n, colors_n, points_n, eye_n, light_n, texels_n, uvs_n, size_n = (
            t.numpy() for t in tables
        )
        faces_n, topology_n, uv_faces_n, levels_n = (t.numpy() for t in index)
        args = (
            hv_n, faces_n, res, consts.to(dt).numpy(), normals_n, colors_n, points_n, eye_n,
            light_n, shade.numpy(), background.detach().to(dt).numpy(), topology_n, max_walk,
            antialias, uvs_n, uv_faces_n, texels_n, levels_n, size_n, rgb.numpy(),
            alpha.numpy(), face_id.numpy(),
        )  # fmt: skip
        ranges = view_ranges(b, threads)
        parts = _run_ranges(_render_forward, ranges, lambda _: args)
        # each range's pairs are the first rows of its arrays (the rest is unused capacity)
        used = [(part[0][: part[2]], part[1][: part[2]]) for part in parts]
        if len(used) == 1:
            pairs, pair_colors = used[0]
        else:
            pairs = np.concatenate([p for p, _ in used])
            pair_colors = np.concatenate([c for _, c in used])
        ctx.save_for_backward(
            *tables,
            index[0],
            index[2],
            index[3],
            face_id,
            torch.from_numpy(pairs),
            torch.from_numpy(pair_colors),
        )
        ctx.shade, ctx.resolution, ctx.ranges = shade, res, ranges
        ctx.mark_non_differentiable(face_id)
        # unused outputs (alpha, face_id) get no zero-filled gradient images
        ctx.set_materialize_grads(False)
        return rgb.reshape(b, h, w, 3), alpha.reshape(b, h, w, 1), face_id

    @staticmethod
    def backward(ctx, grad_rgb, grad_alpha, _grad_face_id):
        saved = ctx.saved_tensors
        hv, normals, colors, points, eye, light, texels, uvs, size = saved[:9]
        faces, uv_faces, levels, face_id, pairs, pair_colors = saved[9:]
        need = ctx.needs_input_grad
        p = face_id.numel()
        g_rgb = hv.new_zeros((p, 3)) if grad_rgb is None else grad_rgb.reshape(p, 3)
        g_rgb = g_rgb.contiguous().to(hv.dtype)
        g_alpha = hv.new_empty(0) if grad_alpha is None else grad_alpha.reshape(p)
        g_alpha = g_alpha.contiguous().to(hv.dtype)
        grad_hv = torch.zeros_like(hv)
        # every table gets a gradient table (dropped when not wanted): no branch per pixel;
        # a thread writes only its views' rows, so tables shared by views (one row, and the
        # texels) get one per thread, summed after
        tables = (normals, colors, light, texels)
        ranges = ctx.ranges
        grads = [torch.zeros_like(t) for t in tables]
        private = [
            [g] + [torch.zeros_like(g) for _ in ranges[1:]]
            if len(ranges) > 1 and (t is texels or t.shape[0] != hv.shape[0])
            else [g] * len(ranges)
            for t, g in zip(tables, grads, strict=True)
        ]
        grad_bg = hv.new_zeros((p, 3) if need[4] else (0, 3))
        # the pairs come view after view: each range takes its own
        pair_view = pairs[:, 0].numpy() // (p // hv.shape[0])
        cuts = np.searchsorted(pair_view, [lo for lo, _ in ranges] + [ranges[-1][1]])
        shared = (
            hv.numpy(), faces.numpy(), ctx.resolution, normals.numpy(), colors.numpy(),
            points.numpy(), eye.numpy(), light.numpy(), ctx.shade.numpy(), face_id.numpy(),
        )  # fmt: skip
        rest = (
            uvs.numpy(), uv_faces.numpy(), texels.numpy(), levels.numpy(), size.numpy(),
            g_rgb.numpy(), g_alpha.numpy(), grad_hv.numpy(),
        )  # fmt: skip
        _run_ranges(
            _render_backward,
            ranges,
            lambda i: (
                *shared,
                pairs[cuts[i] : cuts[i + 1]].numpy(),
                pair_colors[cuts[i] : cuts[i + 1]].numpy(),
                *rest,
                *(own[i].numpy() for own in private),
                grad_bg.numpy(),
            ),
        )
        for g, own in zip(grads, private, strict=True):
            for extra in own[1:]:
                if extra is not g:
                    g += extra
        out = [t if need[i] else None for i, t in zip((1, 2, 3, 5), grads, strict=True)]
        bg = grad_bg.reshape(*face_id.shape, 3) if need[4] else None
        return grad_hv, out[0], out[1], out[2], bg, out[3], *([None] * 15)
