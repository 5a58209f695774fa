"""Shading modes of the renderer: unlit albedo, Lambertian + ambient, normal maps.

Pure per-pixel functions on fragment values (N,C): they know nothing of rasterization.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from textmesh4d.errors import RenderError

ShadingMode = Literal["albedo", "lambert", "normal"]
SHADING_MODES: tuple[str, ...] = ("albedo", "lambert", "normal")


def vertex_normals(vertices: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted unit vertex normals (B,V,3) of vertices (B,V,3) over faces (F,3).

    Vertices that no face uses get a zero normal. Differentiable.
    """
    v0, v1, v2 = (vertices[:, faces[:, i]] for i in range(3))
    face_n = torch.linalg.cross(v1 - v0, v2 - v0, dim=-1)  # length = 2·area: area weighting
    normals = torch.zeros_like(vertices)
    for i in range(3):
        normals = normals.index_add(1, faces[:, i], face_n)
    return torch.nn.functional.normalize(normals, dim=-1, eps=1e-20)


def lambert(
    albedo: Tensor, normal: Tensor, to_light: Tensor, to_eye: Tensor, ambient: float
) -> Tensor:
    """Lambertian shading with ambient term: albedo·(ambient + (1 − ambient)·max(n·l, 0)).

    albedo (N,3), normal (N,3) unit world normals, to_light (N,3) unit direction from the
    surface toward the light, to_eye (N,3) direction toward the eye. Surfaces are two-sided:
    a normal pointing away from the eye is flipped first, so the inside of an open mesh is lit
    like its outside.
    """
    if not 0.0 <= ambient <= 1.0:
        raise RenderError(f"ambient must be in [0, 1], got {ambient}")
    facing = torch.where((normal * to_eye).sum(-1, keepdim=True) < 0, -normal, normal)
    diffuse = (facing * to_light).sum(-1, keepdim=True).clamp_min(0.0)
    return albedo * (ambient + (1.0 - ambient) * diffuse)


def normal_color(normal: Tensor) -> Tensor:
    """World normals (N,3) as colors in [0, 1]: (n + 1)/2."""
    return normal * 0.5 + 0.5
