"""Vertex normals and homogeneous pixel coordinates (compiled CPU path).

Reads the vertices (B,V,3) and faces (F,3), or the vertices and the cameras' pixel
transforms M (B,4,3); writes the area-weighted unit vertex normals (B,V,3) and the
homogeneous pixel coordinates hv (B,V,3) = [x, y, z, 1]·M, and backward the gradients w.r.t.
the vertices (and M), summing a shared mesh's gradient over the views. The autograd
Functions ``VertexNormals`` and ``PixelCoordinates`` are in :mod:`.functions`.

Rules of docs/rendering.md it follows ("The one-pass render", the vertex normals and pixel
coordinates; "Rules the kernels follow"): helpers take arrays without branches or only
scalars; values stay in the input's dtype. The PyTorch ``shading.vertex_normals`` and
``rasterizer.pixel_transform`` are the references.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .shading import _unit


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
