"""Uniform sampling of points on a triangle surface, and evaluating them on deformed frames.

A sample is a face index and barycentric coordinates, so the same samples can be read off
any mesh with the same faces (the canonical mesh and every frame of a sequence).
"""

from __future__ import annotations

import torch
from torch import Tensor

from textmesh4d.errors import MeshError
from textmesh4d.geometry.operators import face_areas


def sample_surface(
    vertices: Tensor, faces: Tensor, num_points: int, generator: torch.Generator | None = None
) -> tuple[Tensor, Tensor]:
    """Points distributed uniformly by area on the surface ``vertices: (V,3)``, ``faces: (F,3)``.

    Faces are drawn with probability proportional to their area (with replacement), and a
    point uniformly inside the chosen triangle (``b = (1 − √u, √u (1 − v), √u v)`` for
    ``u, v`` uniform in [0, 1)). ``generator`` (on the vertices' device) makes the draw
    reproducible.

    Returns ``face_index: (N,) long`` and ``barycentric: (N,3)`` in the vertices' dtype,
    both on the vertices' device, with ``N = num_points``.
    """
    if num_points < 1:
        raise MeshError(f"num_points must be at least 1, got {num_points}")
    if faces.ndim != 2 or faces.shape[-1] != 3 or faces.shape[0] == 0:
        raise MeshError(f"faces must be a non-empty (F,3) tensor, got shape {tuple(faces.shape)}")
    areas = face_areas(vertices.detach(), faces)
    total = areas.sum()
    if not bool(torch.isfinite(total)) or float(total) <= 0.0:
        raise MeshError("cannot sample a surface whose total area is zero or not finite")
    face_index = torch.multinomial(areas, num_points, replacement=True, generator=generator)
    uv = torch.rand(
        num_points, 2, generator=generator, device=vertices.device, dtype=vertices.dtype
    )
    root = uv[:, 0].sqrt()
    barycentric = torch.stack([1.0 - root, root * (1.0 - uv[:, 1]), root * uv[:, 1]], dim=-1)
    return face_index, barycentric


def interpolate_points(
    vertices: Tensor, faces: Tensor, face_index: Tensor, barycentric: Tensor
) -> Tensor:
    """Positions (..., N, 3) of surface samples on ``vertices: (..., V, 3)``.

    ``faces: (F,3)``, ``face_index: (N,)`` and ``barycentric: (N,3)`` as returned by
    :func:`sample_surface`; any leading batch (frames) of ``vertices`` is kept.
    Differentiable with respect to ``vertices``.
    """
    if face_index.shape[0] != barycentric.shape[0] or barycentric.shape[-1] != 3:
        raise MeshError(
            f"face_index (N,) and barycentric (N,3) disagree: {tuple(face_index.shape)} "
            f"and {tuple(barycentric.shape)}"
        )
    corners = faces[face_index]  # (N,3)
    weights = barycentric.to(vertices.dtype)
    points = weights[:, 0, None] * vertices[..., corners[:, 0], :]
    points = points + weights[:, 1, None] * vertices[..., corners[:, 1], :]
    return points + weights[:, 2, None] * vertices[..., corners[:, 2], :]
