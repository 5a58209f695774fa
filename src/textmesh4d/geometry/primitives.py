"""Procedural triangle meshes: spheres, planes, tubes, boxes, tori.

Used by tests (known shapes), the built-in 4D scenes and benchmarks. Every function
returns float32 vertices (V,3) and int64 faces (F,3) with counter-clockwise winding seen
from outside (outward normals); the ``*_uv`` variants also return face-varying UVs
(T,2) and per-corner UV indices (F,3).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor


def _out(v: np.ndarray, f: np.ndarray) -> tuple[Tensor, Tensor]:
    return torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)), torch.from_numpy(
        np.ascontiguousarray(f, dtype=np.int64)
    )


def icosphere(subdivisions: int = 3, radius: float = 1.0) -> tuple[Tensor, Tensor]:
    """A geodesic sphere: 10·4^s + 2 vertices (V,3), 20·4^s faces (F,3)."""
    t = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
        dtype=np.float64,
    )  # fmt: skip
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=np.int64,
    )  # fmt: skip
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdivisions):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = v[uniq].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.reshape(3, -1).T + len(v)  # (F,3): midpoints of edges 01, 12, 20
        v = np.concatenate([v, mid])
        f = np.concatenate(
            [
                np.stack([f[:, 0], m[:, 0], m[:, 2]], 1),
                np.stack([f[:, 1], m[:, 1], m[:, 0]], 1),
                np.stack([f[:, 2], m[:, 2], m[:, 1]], 1),
                m,
            ]
        )
    return _out(v * radius, f)


def uv_sphere(n_lat: int = 32, n_lon: int = 64, radius: float = 1.0) -> tuple[Tensor, Tensor]:
    """A latitude/longitude sphere with single pole vertices (closed, genus 0)."""
    lat = np.linspace(0, math.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0, 2 * math.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    ring = np.stack([np.sin(la) * np.sin(lo), np.cos(la), np.sin(la) * np.cos(lo)], -1).reshape(
        -1, 3
    )
    v = np.concatenate([[[0, 1, 0]], ring, [[0, -1, 0]]]) * radius
    idx = np.arange(ring.shape[0]).reshape(n_lat - 1, n_lon) + 1
    nxt = np.roll(idx, -1, axis=1)
    faces = [np.stack([np.zeros(n_lon, np.int64), idx[0], nxt[0]], 1)]
    a, b, c, d = idx[:-1], nxt[:-1], idx[1:], nxt[1:]
    faces += [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)]
    south = len(v) - 1
    faces.append(np.stack([np.full(n_lon, south), nxt[-1], idx[-1]], 1))
    return _out(v, np.concatenate(faces))


def grid_uv(
    nx: int = 16, ny: int = 16, width: float = 2.0, height: float = 2.0
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """A flat rectangle in the XY plane (normal +Z), centered at the origin.

    Returns vertices ((nx+1)(ny+1),3), faces (2·nx·ny,3), uvs ((nx+1)(ny+1),2) and
    uv_faces (= faces): UV (0,0) at the bottom-left corner, (1,1) top-right.
    """
    xs = np.linspace(-width / 2, width / 2, nx + 1)
    ys = np.linspace(-height / 2, height / 2, ny + 1)
    X, Y = np.meshgrid(xs, ys, indexing="xy")  # (ny+1, nx+1)
    v = np.stack([X, Y, np.zeros_like(X)], -1).reshape(-1, 3)
    uv = np.stack([(X + width / 2) / width, (Y + height / 2) / height], -1).reshape(-1, 2)
    idx = np.arange((nx + 1) * (ny + 1)).reshape(ny + 1, nx + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f = np.concatenate(
        [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
    )
    vt, ft = _out(v, f)
    return vt, ft, torch.from_numpy(uv.astype(np.float32)), ft.clone()


def grid(
    nx: int = 16, ny: int = 16, width: float = 2.0, height: float = 2.0
) -> tuple[Tensor, Tensor]:
    """:func:`grid_uv` without the UVs: an open plane with one boundary loop."""
    v, f, _, _ = grid_uv(nx, ny, width, height)
    return v, f


def tube(
    n_around: int = 24,
    n_along: int = 16,
    radius: float = 0.25,
    length: float = 2.0,
    capped: bool = True,
) -> tuple[Tensor, Tensor]:
    """A cylinder along +Y centered at the origin; closed with fan caps when ``capped``."""
    theta = np.linspace(0, 2 * math.pi, n_around, endpoint=False)
    ys = np.linspace(-length / 2, length / 2, n_along + 1)
    T, Y = np.meshgrid(theta, ys, indexing="xy")
    v = np.stack([radius * np.sin(T), Y, radius * np.cos(T)], -1).reshape(-1, 3)
    idx = np.arange(v.shape[0]).reshape(n_along + 1, n_around)
    nxt = np.roll(idx, -1, axis=1)
    a, b, c, d = idx[:-1], nxt[:-1], idx[1:], nxt[1:]
    faces = [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
    if capped:
        bottom, top = len(v), len(v) + 1
        v = np.concatenate([v, [[0, -length / 2, 0], [0, length / 2, 0]]])
        faces.append(np.stack([np.full(n_around, bottom), nxt[0], idx[0]], 1))
        faces.append(np.stack([np.full(n_around, top), idx[-1], nxt[-1]], 1))
    return _out(v, np.concatenate(faces))


def box(
    size: tuple[float, float, float] = (1.0, 1.0, 1.0), segments: int = 1
) -> tuple[Tensor, Tensor]:
    """An axis-aligned closed box centered at the origin, each side split ``segments``²."""
    n = segments
    s = np.linspace(-0.5, 0.5, n + 1)
    verts, faces, offset = [], [], 0
    for axis in range(3):
        for sign in (-1.0, 1.0):
            U, W = np.meshgrid(s, s, indexing="xy")
            p = np.zeros(U.shape + (3,))
            u_ax, w_ax = (axis + 1) % 3, (axis + 2) % 3
            p[..., axis] = 0.5 * sign
            p[..., u_ax] = U
            p[..., w_ax] = W
            idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1) + offset
            a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
            q = [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
            f = np.concatenate(q)
            if sign < 0:
                f = f[:, [0, 2, 1]]
            verts.append(p.reshape(-1, 3))
            faces.append(f)
            offset += (n + 1) ** 2
    v = np.concatenate(verts) * np.asarray(size)
    f = np.concatenate(faces)
    # weld the shared edge vertices of neighbouring sides
    key = np.round(v * 1e6).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return _out(v[first], inv.reshape(-1)[f])


def torus(
    n_major: int = 48, n_minor: int = 24, major_radius: float = 0.7, minor_radius: float = 0.25
) -> tuple[Tensor, Tensor]:
    """A ring torus around the Y axis (closed, genus 1)."""
    u = np.linspace(0, 2 * math.pi, n_major, endpoint=False)
    w = np.linspace(0, 2 * math.pi, n_minor, endpoint=False)
    U, W = np.meshgrid(u, w, indexing="ij")
    r = major_radius + minor_radius * np.cos(W)
    v = np.stack([r * np.sin(U), minor_radius * np.sin(W), r * np.cos(U)], -1).reshape(-1, 3)
    idx = np.arange(n_major * n_minor).reshape(n_major, n_minor)
    nu, nw = np.roll(idx, -1, axis=0), np.roll(idx, -1, axis=1)
    nuw = np.roll(nu, -1, axis=1)
    f = np.concatenate(
        [np.stack([idx, nu, nuw], -1).reshape(-1, 3), np.stack([idx, nuw, nw], -1).reshape(-1, 3)]
    )
    return _out(v, f)
