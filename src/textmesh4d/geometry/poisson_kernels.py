"""Compiled CPU kernels (numba) of the Poisson solve's fixed products, for CPU tensors.

:class:`~textmesh4d.geometry.poisson.PoissonSolver` solves N Jacobian fields as the 3N
float64 columns of one right-hand side B (V, 3N), column ``3n + c`` holding coordinate c of
field n. These kernels go straight between that layout and the caller's tensors, one pass
each, with no sparse matrix, transposes or dtype round trips:

- :func:`divergence` — ``B = Gᵀ M J`` from the Jacobians (N, F, 3, 3), float32 or float64
  read as they are, accumulated in float64; the pinned rows are zeroed.
- :func:`centred_output` — the solution X (V, 3N) moved to the rest centroid per component
  and written as the output (N, V, 3) in its dtype.
- :func:`centred_adjoint` — the output gradient (N, V, 3) through the adjoint of that
  centring into (V, 3N) float64, pinned rows zeroed.
- :func:`weighted_gradient` — ``M G Y`` for the backward's solution Y (V, 3N), written as the
  Jacobians' gradient (N, F, 3, 3) in its dtype.
- :func:`lu_solve` — X = A⁻¹ B for the (V, 3N) columns from SuperLU's factor of A, both
  triangles row by row on the row-major columns: each factor entry is one contiguous
  3N-wide multiply-add (SIMD across the columns), where a column-major solve (SciPy, or
  cholespy's reference BLAS) walks the factor once per column or gathers rows.

Per face f, ``W[f, i, k] = |f| · ∂φ_i/∂x_k`` is the area-weighted gradient of the hat
function of its corner i, so ``(Gᵀ M J)[v, c] = Σ_{f, i: F[f,i] = v} Σ_k J[f, c, k] W[f, i, k]``
and ``(M G Y)[f, c, k] = Σ_i W[f, i, k] Y[F[f, i], c]``. Faces are visited in order and
frames inside each face, so the rows of B that consecutive faces touch stay in cache. The
kernels are serial and compiled once per machine and dtype into numba's cache.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def divergence(jac, faces, weighted, pinned, out):
    """``out`` (V, 3N) float64 ← Gᵀ M J for jac (N, F, 3, 3); rows in ``pinned`` (P,) zeroed.

    ``faces`` (F, 3) int64, ``weighted`` (F, 3, 3) float64 (W above)."""
    num = jac.shape[0]
    out[:] = 0.0
    for f in range(faces.shape[0]):
        v0, v1, v2 = faces[f, 0], faces[f, 1], faces[f, 2]
        w = weighted[f]
        for n in range(num):
            for c in range(3):
                j0 = np.float64(jac[n, f, c, 0])
                j1 = np.float64(jac[n, f, c, 1])
                j2 = np.float64(jac[n, f, c, 2])
                col = 3 * n + c
                out[v0, col] += j0 * w[0, 0] + j1 * w[0, 1] + j2 * w[0, 2]
                out[v1, col] += j0 * w[1, 0] + j1 * w[1, 1] + j2 * w[1, 2]
                out[v2, col] += j0 * w[2, 0] + j1 * w[2, 1] + j2 * w[2, 2]
    for p in pinned:
        out[p] = 0.0


@njit(cache=True)
def centred_output(x, labels, weights, centroids, out):
    """``out`` (N, V, 3) ← x (V, 3N) minus its area-weighted mean per component plus the rest
    centroid ``centroids`` (C, 3); ``labels`` (V,) int64 components, ``weights`` (V,) float64
    summing to 1 per component."""
    num_vertices, cols = x.shape
    means = np.zeros((centroids.shape[0], cols))
    for v in range(num_vertices):
        row, w = means[labels[v]], weights[v]
        for k in range(cols):
            row[k] += w * x[v, k]
    for v in range(num_vertices):
        label = labels[v]
        for n in range(cols // 3):
            for c in range(3):
                out[n, v, c] = (x[v, 3 * n + c] - means[label, 3 * n + c]) + centroids[label, c]


@njit(cache=True)
def centred_adjoint(grad, labels, weights, num_components, pinned, out):
    """``out`` (V, 3N) float64 ← the adjoint of :func:`centred_output`'s centring applied to
    grad (N, V, 3): ``g[v] − w[v] Σ_{u in v's component} g[u]``; rows in ``pinned`` zeroed."""
    num, num_vertices = grad.shape[0], grad.shape[1]
    sums = np.zeros((num_components, 3 * num))
    for v in range(num_vertices):
        row = sums[labels[v]]
        for n in range(num):
            for c in range(3):
                g = np.float64(grad[n, v, c])
                out[v, 3 * n + c] = g
                row[3 * n + c] += g
    for v in range(num_vertices):
        row, w = sums[labels[v]], weights[v]
        for k in range(3 * num):
            out[v, k] -= w * row[k]
    for p in pinned:
        out[p] = 0.0


@njit(cache=True)
def weighted_gradient(y, faces, weighted, out):
    """``out`` (N, F, 3, 3) ← M G y for y (V, 3N) float64: ``out[n, f, c, k]`` is
    ``Σ_i W[f, i, k] y[F[f, i], 3n + c]``."""
    num = out.shape[0]
    for f in range(faces.shape[0]):
        v0, v1, v2 = faces[f, 0], faces[f, 1], faces[f, 2]
        w = weighted[f]
        for n in range(num):
            for c in range(3):
                col = 3 * n + c
                y0, y1, y2 = y[v0, col], y[v1, col], y[v2, col]
                for k in range(3):
                    out[n, f, c, k] = y0 * w[0, k] + y1 * w[1, k] + y2 * w[2, k]


@njit(cache=True)
def lu_solve(l_ptr, l_idx, l_val, u_ptr, u_idx, u_val, u_inv, perm_r, perm_c, b, work, x):
    """``x`` (V, K) ← A⁻¹ b for b (V, K) float64, with ``Pr A Pc = L U`` (SuperLU).

    L: strictly lower part in CSR (``l_ptr``, ``l_idx``, ``l_val``; unit diagonal), U:
    strictly upper part in CSR and ``u_inv`` (V,) the inverse of its diagonal; ``perm_r``,
    ``perm_c`` SuperLU's permutations; ``work`` (V, K) scratch. ``x`` may not be ``b``."""
    n, k = b.shape
    acc = np.empty(k)  # its own memory: the column loop vectorizes (no aliasing with work)
    for i in range(n):
        work[perm_r[i], :] = b[i, :]
    for i in range(n):
        for c in range(k):
            acc[c] = work[i, c]
        for p in range(l_ptr[i], l_ptr[i + 1]):
            j, a = l_idx[p], l_val[p]
            for c in range(k):
                acc[c] -= a * work[j, c]
        for c in range(k):
            work[i, c] = acc[c]
    for i in range(n - 1, -1, -1):
        for c in range(k):
            acc[c] = work[i, c]
        for p in range(u_ptr[i], u_ptr[i + 1]):
            j, a = u_idx[p], u_val[p]
            for c in range(k):
                acc[c] -= a * work[j, c]
        inv = u_inv[i]
        for c in range(k):
            work[i, c] = acc[c] * inv
    for i in range(n):
        x[i, :] = work[perm_c[i], :]
