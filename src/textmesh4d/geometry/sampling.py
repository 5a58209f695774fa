"""Uniform sampling of points on a triangle surface, and evaluating them on deformed frames.

A sample is a face index and barycentric coordinates, so the same samples can be read off
any mesh with the same faces (the canonical mesh and every frame of a sequence).
:func:`farthest_point_sampling` picks well-spread vertices (the handles of a rig).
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
    ``u, v`` uniform in [0, 1)). ``generator`` makes the draw reproducible; the draw runs
    on the generator's device (a CPU generator gives the same samples for CPU and CUDA
    vertices) and the result is moved to the vertices' device.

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
    draw_on = generator.device if generator is not None else vertices.device
    face_index = torch.multinomial(
        areas.to(draw_on), num_points, replacement=True, generator=generator
    ).to(vertices.device)
    uv = torch.rand(num_points, 2, generator=generator, device=draw_on, dtype=vertices.dtype)
    uv = uv.to(vertices.device)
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


def farthest_point_sampling(points: Tensor, count: int) -> Tensor:
    """Indices (count,) long of ``count`` well-spread rows of ``points: (N,3)``.

    Greedy farthest-point sampling in Euclidean distance: the first index is the point
    farthest from the points' mean, each next one the point farthest from all chosen so
    far (ties to the lowest index). Deterministic; ``count`` must lie in [1, N].
    """
    n = points.shape[0]
    if not 1 <= count <= n:
        raise MeshError(f"cannot pick {count} of {n} points")
    p = points.detach()
    chosen = torch.empty(count, dtype=torch.long, device=p.device)
    distance = ((p - p.mean(0)) ** 2).sum(-1)
    for i in range(count):
        chosen[i] = distance.argmax()
        step = ((p - p[chosen[i]]) ** 2).sum(-1)
        distance = step if i == 0 else torch.minimum(distance, step)
    return chosen
