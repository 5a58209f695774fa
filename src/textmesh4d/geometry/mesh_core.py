"""The project's triangle mesh type: :class:`Mesh` (welded positions, face-varying UVs,
texture, vertex colors), :class:`MeshReport` (what loading found and repaired) and
:class:`Normalization` with :func:`normalize_mesh`.

Every mesh module imports the type from here (:mod:`.mesh_io`, :mod:`.mesh_repair`, and
:mod:`.mesh`, which re-exports it with the readers), so imports run one way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from textmesh4d.errors import MeshError


@dataclass
class Normalization:
    """The similarity that took a mesh from the user's units into the unit box.

    ``normalized = (original - offset) * scale``; exports apply :meth:`undo`.
    """

    offset: Tensor
    """(3,) float: the original bounding box center."""
    scale: float
    """Factor applied after centering (1 / largest bounding-box side)."""

    def apply(self, points: Tensor) -> Tensor:
        """(..., 3) original units → normalized."""
        return (points - self.offset.to(points)) * self.scale

    def undo(self, points: Tensor) -> Tensor:
        """(..., 3) normalized → original units."""
        return points / self.scale + self.offset.to(points)


@dataclass
class MeshReport:
    """What loading found and repaired (printed by ``textmesh4d mesh-info``)."""

    source: str = ""
    """The file the mesh came from."""
    degenerate_faces_removed: int = 0
    """Faces dropped because they were zero-area or repeated a vertex."""
    duplicate_vertices_merged: int = 0
    """Vertices welded because they had identical positions."""
    unreferenced_vertices_removed: int = 0
    """Vertices no face used."""
    duplicate_faces_removed: int = 0
    """Faces that repeated another face's vertices."""
    components: int = 1
    """Connected components (kept)."""
    boundary_loops: int = 0
    """Open boundary loops (kept)."""
    non_manifold_edges: int = 0
    """Edges shared by more than two faces (reported)."""
    warnings: list[str] = field(default_factory=list)
    """Warnings raised while loading (missing .mtl, missing texture, repairs)."""


@dataclass
class Mesh:
    """A triangle mesh with optional face-varying UVs, texture and vertex colors.

    Positions are welded for geometry; UVs stay per corner (``uv_faces``), so UV seams do
    not cut the surface.
    """

    vertices: Tensor
    """(V,3) float32 positions."""
    faces: Tensor
    """(F,3) int64 vertex indices, counter-clockwise seen from outside."""
    uvs: Tensor | None = None
    """(T,2) float32 texture coordinates, (0,0) at the bottom-left of the image (glTF flips v)."""
    uv_faces: Tensor | None = None
    """(F,3) int64 per-corner indices into ``uvs``."""
    texture: Tensor | None = None
    """(H,W,3) float32 RGB in [0,1], row 0 at the top of the image."""
    vertex_colors: Tensor | None = None
    """(V,3) float32 RGB in [0,1]."""
    normalization: Normalization | None = None
    """Set by normalization: how to return to the user's units."""
    report: MeshReport = field(default_factory=MeshReport)
    """What loading found and repaired."""

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def has_uvs(self) -> bool:
        return self.uvs is not None and self.uv_faces is not None

    def to(self, device: torch.device | str) -> Mesh:
        """A copy with every tensor on ``device``."""
        mv = lambda t: None if t is None else t.to(device)  # noqa: E731
        return Mesh(
            mv(self.vertices), mv(self.faces), mv(self.uvs), mv(self.uv_faces), mv(self.texture),
            mv(self.vertex_colors), self.normalization, self.report,
        )  # fmt: skip


def normalize_mesh(mesh: Mesh) -> Mesh:
    """A copy of ``mesh`` centered at the origin with its largest bounding-box side 1.

    The returned mesh's ``normalization`` maps back to the units of the mesh as given: if
    ``mesh`` was normalized before, the two similarities are composed, so
    ``normalization.undo`` always returns the user's original coordinates.
    """
    v = mesh.vertices.double()
    lo, hi = v.min(0).values, v.max(0).values
    side = float((hi - lo).max())
    if not math.isfinite(side) or side <= 0.0:
        raise MeshError(f"{mesh.report.source or 'mesh'}: zero-size bounding box, cannot normalize")
    center = (lo + hi) / 2
    scale = 1.0 / side
    normalized = ((v - center) * scale).to(mesh.vertices.dtype)
    if mesh.normalization is None:
        norm = Normalization(offset=center, scale=scale)  # float64: exact for far-off origins
    else:  # compose: original → previous normalized → new normalized
        prev = mesh.normalization
        offset = prev.offset.double() + center / prev.scale
        norm = Normalization(offset=offset, scale=prev.scale * scale)
    return Mesh(
        normalized, mesh.faces, mesh.uvs, mesh.uv_faces, mesh.texture, mesh.vertex_colors,
        norm, mesh.report,
    )  # fmt: skip
