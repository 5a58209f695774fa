"""Validation and repair of a mesh as read from a file (:class:`_Raw`) into a
:class:`~textmesh4d.geometry.mesh_core.Mesh`, for :func:`~textmesh4d.geometry.mesh_io.load_mesh`.

Validation (raised as :class:`~textmesh4d.errors.MeshError` with a one-line message): no
faces (a point cloud), NaN/Inf coordinates on used vertices, vertex or UV indices out of
range, coordinates beyond float32. (A missing file, a folder or an unreadable or
unsupported file fails in the reader.)

Repairs (done when ``process=True``, in this order, each counted in
:class:`~textmesh4d.geometry.mesh_core.MeshReport`):

1. vertices with identical positions are merged (expected for STL and seam-split formats,
   so counted without a warning);
2. degenerate faces — a repeated vertex or an area below 1e-12 of the squared
   bounding-box diagonal — are removed, with a warning;
3. duplicate faces — the same three vertices in any order as an earlier face — are
   removed, with a warning;
4. vertices no face uses are removed, with a warning; UVs no corner uses are dropped and
   identical UVs share one entry.

Reported and kept: connected components, open boundary loops (the cycle rank of the
boundary-edge graph, so two loops touching at a vertex count as two), non-manifold edges
(edges of more than two faces; with a warning). Several textured materials are merged into
one texture atlas.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from textmesh4d.errors import MeshError
from textmesh4d.geometry.mesh_core import Mesh, MeshReport

# Relative area below which a face counts as zero-area: 1e-12 · (bounding-box diagonal)².
_ZERO_AREA = 1e-12


@dataclass
class _Raw:
    """A mesh as read from a file, before validation (numpy, float64 positions)."""

    positions: np.ndarray  # (N,3) float64
    faces: np.ndarray  # (F,3) int64
    uvs: np.ndarray | None = None  # (T,2) float64
    uv_faces: np.ndarray | None = None  # (F,3) int64
    colors: np.ndarray | None = None  # (N,3) float64 in [0,1]
    face_material: np.ndarray | None = None  # (F,) int64 into images, -1 for none
    images: list[np.ndarray | None] = field(default_factory=list)  # (H,W,3) float32 each
    warnings: list[str] = field(default_factory=list)


def build_mesh(raw: _Raw, path: Path, process: bool) -> Mesh:
    """Validate, merge textures, repair (``process``) and analyze ``raw`` into a Mesh."""
    report = MeshReport(source=str(path), warnings=list(raw.warnings))
    v, f = raw.positions, raw.faces
    if len(f) == 0:
        raise MeshError(f"{path}: no faces" + (" (a point cloud?)" if len(v) else " (not a mesh?)"))
    if f.min() < 0 or f.max() >= len(v):
        bad = int(((f < 0) | (f >= len(v))).any(axis=1).sum())
        raise MeshError(
            f"{path}: {bad} faces index vertices out of range (the file has {len(v)} vertices)"
        )
    bad_coords = ~np.isfinite(v[f]).all(axis=(1, 2))
    if bad_coords.any() or (not process and not np.isfinite(v).all()):
        raise MeshError(f"{path}: NaN or Inf vertex coordinates (in {int(bad_coords.sum())} faces)")
    uvs, ft = raw.uvs, raw.uv_faces
    if uvs is not None:
        if ft.min() < 0 or ft.max() >= len(uvs):
            raise MeshError(
                f"{path}: texture coordinate indices out of range (the file has {len(uvs)} UVs)"
            )
        if not np.isfinite(uvs[ft]).all():
            raise MeshError(f"{path}: NaN or Inf texture coordinates")
    if np.abs(v[f]).max() > np.finfo(np.float32).max:
        raise MeshError(f"{path}: vertex coordinates beyond the float32 range")
    colors = raw.colors
    uvs, ft, texture = _merge_textures(uvs, ft, raw.face_material, raw.images, report)

    if process:
        # 1. weld identical positions (first occurrence keeps its index order)
        _, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
        order = np.argsort(first)
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        report.duplicate_vertices_merged = len(v) - len(first)
        f = rank[inverse.reshape(-1)][f]
        v = v[first[order]]
        colors = None if colors is None else colors[first[order]]
        # 2. degenerate faces
        diag2 = float(((v[f].reshape(-1, 3).max(0) - v[f].reshape(-1, 3).min(0)) ** 2).sum())
        keep = ~_degenerate(v, f, _ZERO_AREA * diag2)
        report.degenerate_faces_removed = int((~keep).sum())
        if report.degenerate_faces_removed:
            report.warnings.append(
                f"removed {report.degenerate_faces_removed} degenerate (zero-area) faces"
            )
        f, ft = f[keep], None if ft is None else ft[keep]
        # 3. duplicate faces (same vertex set as an earlier face)
        if len(f):
            _, first_face = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
            keep = np.zeros(len(f), bool)
            keep[first_face] = True
            report.duplicate_faces_removed = int((~keep).sum())
            if report.duplicate_faces_removed:
                report.warnings.append(f"removed {report.duplicate_faces_removed} duplicate faces")
            f, ft = f[keep], None if ft is None else ft[keep]
        if len(f) == 0:
            raise MeshError(f"{path}: no faces left after removing degenerate faces")
        # 4. unreferenced vertices (and UVs)
        used = np.zeros(len(v), bool)
        used[f.reshape(-1)] = True
        report.unreferenced_vertices_removed = int((~used).sum())
        if report.unreferenced_vertices_removed:
            report.warnings.append(
                f"removed {report.unreferenced_vertices_removed} unreferenced vertices"
            )
            remap = np.cumsum(used) - 1
            f, v = remap[f], v[used]
            colors = None if colors is None else colors[used]
        if uvs is not None:  # keep the UVs corners use, each distinct value once
            used_uv = np.unique(ft.reshape(-1))
            uvs, inverse = np.unique(uvs[used_uv], axis=0, return_inverse=True)
            remap = np.zeros(int(used_uv.max()) + 1, np.int64)
            remap[used_uv] = inverse.reshape(-1)
            ft = remap[ft]

    report.components, report.boundary_loops, report.non_manifold_edges = _topology(f)
    if report.non_manifold_edges:
        report.warnings.append(
            f"non-manifold edges (shared by more than two faces): {report.non_manifold_edges}"
        )
    as_t = lambda a, dt: None if a is None else torch.from_numpy(np.ascontiguousarray(a, dtype=dt))  # noqa: E731
    return Mesh(
        vertices=as_t(v, np.float32), faces=as_t(f, np.int64), uvs=as_t(uvs, np.float32),
        uv_faces=as_t(ft, np.int64), texture=as_t(texture, np.float32),
        vertex_colors=as_t(None if colors is None else np.clip(colors, 0, 1), np.float32), report=report,
    )  # fmt: skip


def _merge_textures(
    uvs: np.ndarray | None,
    uv_faces: np.ndarray | None,
    face_material: np.ndarray | None,
    images: list[np.ndarray | None],
    report: MeshReport,
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """One texture for the whole mesh: several distinct images are packed side by side.

    Each image keeps its pixels; its faces' UVs are scaled into its slot of the atlas
    (images shorter than the tallest sit at the bottom, where v = 0). Corners whose
    (UV, material) pair is the same share one UV entry.
    """
    if uvs is None or face_material is None:
        return uvs, uv_faces, None
    distinct = {id(im): im for im in images if im is not None}
    if not distinct:
        return uvs, uv_faces, None
    if len(distinct) == 1:
        return uvs, uv_faces, next(iter(distinct.values()))
    slots = list(distinct.values())
    height = max(im.shape[0] for im in slots)
    width = sum(im.shape[1] for im in slots)
    atlas = np.zeros((height, width, 3), np.float32)
    scale_offset = np.zeros((len(images), 4))  # su, sv, ou, ov per material
    scale_offset[:, :2] = 1.0
    x = 0
    slot_x: dict[int, int] = {}
    for im in slots:
        atlas[height - im.shape[0] :, x : x + im.shape[1]] = im
        slot_x[id(im)] = x
        x += im.shape[1]
    for k, im in enumerate(images):
        if im is not None:
            scale_offset[k] = [
                im.shape[1] / width,
                im.shape[0] / height,
                slot_x[id(im)] / width,
                0.0,
            ]
    corner_mat = np.repeat(face_material, 3)
    corner_uv = uv_faces.reshape(-1)
    textured = corner_mat >= 0
    if ((uvs[corner_uv[textured]] < 0) | (uvs[corner_uv[textured]] > 1)).any():
        report.warnings.append(
            "texture coordinates outside [0,1] with several textures: tiling is lost in the atlas"
        )
    key = np.stack([corner_uv, corner_mat], 1)
    uniq, inverse = np.unique(key, axis=0, return_inverse=True)
    so = np.where(
        (uniq[:, 1] >= 0)[:, None], scale_offset[np.maximum(uniq[:, 1], 0)], [1.0, 1.0, 0.0, 0.0]
    )
    new_uvs = uvs[uniq[:, 0]] * so[:, :2] + so[:, 2:]
    return new_uvs, inverse.reshape(-1, 3), atlas


def _degenerate(v: np.ndarray, f: np.ndarray, min_area: float) -> np.ndarray:
    """(F,) bool: faces that repeat a vertex or whose area is at most ``min_area``."""
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    p = v[f]
    area2x = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    return repeated | (area2x <= 2.0 * min_area)


def _topology(faces: np.ndarray) -> tuple[int, int, int]:
    """(connected components, boundary loops, non-manifold edges) of a triangle mesh.

    Components count vertices that some face uses, connected through faces. Boundary
    loops are the cycle rank E − V + C of the graph of edges with one face.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    n = int(faces.max()) + 1
    keys, counts = np.unique(edges[:, 0] * n + edges[:, 1], return_counts=True)  # 1D: fast
    uniq = np.stack([keys // n, keys % n], axis=1)
    non_manifold = int((counts > 2).sum())

    def cycle_graph(e: np.ndarray) -> tuple[int, int]:
        """(components, cycle rank) of the graph with edges ``e`` over the vertices they touch."""
        if len(e) == 0:
            return 0, 0
        nodes, local = np.unique(e, return_inverse=True)
        local = local.reshape(-1, 2)
        size = len(nodes)
        adj = coo_matrix((np.ones(len(local)), (local[:, 0], local[:, 1])), shape=(size, size))
        c = connected_components(adj, directed=False)[0]
        return int(c), len(e) - size + int(c)

    components, _ = cycle_graph(uniq)
    _, loops = cycle_graph(uniq[counts == 1])
    return components, loops, non_manifold
