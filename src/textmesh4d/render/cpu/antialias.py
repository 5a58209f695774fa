"""Edge topology, silhouette pairs and the analytic antialiasing blend (compiled CPU path).

Reads the faces (F,3), one view's face-id and depth images and projected vertices; writes
the face across each edge (:func:`edge_topology`, (F,3), −1 on boundaries), the pixel pairs
across silhouette edges with the edge each crosses (:func:`silhouette_pairs`,
:func:`_view_pairs`, rows (M,4)), and the blended image and its gradients w.r.t. the colors
and the projected edge vertices (:func:`antialias_apply`, :func:`antialias_backward`). The
one-pass render (:mod:`.forward`) calls its pieces (:func:`_face_orientation`,
:func:`_mark_silhouettes`, :func:`_pair_rows`, :func:`_crossing`) band by band; the
autograd Function ``Antialias`` is in :mod:`.functions`.

Rules of docs/rendering.md it follows ("The fragment path", ``edge_topology``,
``silhouette_pairs`` + ``Antialias``; "Rules the kernels follow"): the same pairing, walk and
blend as the PyTorch ``antialias``; only pixels within :data:`MARK_MARGIN` of a silhouette
edge start a pair test (marked per row, with an index of set words the scan walks), edges
with an end beyond :data:`FAR_EDGE` pixels mark their whole box; per-walk code in the loop
bodies, not in helpers that take arrays. No fastmath: it must round as the PyTorch path.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.cpython.unsafe.numbers import trailing_zeros

from .common import _ceil, _floor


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
