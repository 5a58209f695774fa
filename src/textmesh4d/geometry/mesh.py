"""The project's triangle mesh, in one import: :class:`Mesh`, :class:`MeshReport`,
:class:`Normalization` and :func:`normalize_mesh` (defined in :mod:`.mesh_core`),
:func:`load_mesh` and :func:`save_obj` (:mod:`.mesh_io`; validation and repairs of a mesh as
read in :mod:`.mesh_repair`), and :func:`mesh_summary` (what ``textmesh4d mesh-info`` prints).
"""

from __future__ import annotations

from textmesh4d.geometry.mesh_core import Mesh, MeshReport, Normalization, normalize_mesh
from textmesh4d.geometry.mesh_io import load_mesh, save_obj

__all__ = [
    "Mesh",
    "MeshReport",
    "Normalization",
    "load_mesh",
    "mesh_summary",
    "normalize_mesh",
    "save_obj",
]


def mesh_summary(mesh: Mesh) -> dict:
    """What ``textmesh4d mesh-info`` prints: counts, repairs, attributes, bounding box.

    JSON-ready (plain ints, floats, strings, lists).
    """
    r = mesh.report
    v = mesh.vertices.detach().double()
    lo, hi = v.min(0).values, v.max(0).values
    texture = (
        None if mesh.texture is None else [int(mesh.texture.shape[1]), int(mesh.texture.shape[0])]
    )
    return {
        "source": r.source,
        "vertices": mesh.num_vertices,
        "faces": mesh.num_faces,
        "components": r.components,
        "boundary_loops": r.boundary_loops,
        "non_manifold_edges": r.non_manifold_edges,
        "degenerate_faces_removed": r.degenerate_faces_removed,
        "duplicate_faces_removed": r.duplicate_faces_removed,
        "duplicate_vertices_merged": r.duplicate_vertices_merged,
        "unreferenced_vertices_removed": r.unreferenced_vertices_removed,
        "uvs": 0 if mesh.uvs is None else int(mesh.uvs.shape[0]),
        "texture": texture,
        "vertex_colors": mesh.vertex_colors is not None,
        "bbox_min": lo.tolist(),
        "bbox_max": hi.tolist(),
        "bbox_size": (hi - lo).tolist(),
        "warnings": list(r.warnings),
    }
