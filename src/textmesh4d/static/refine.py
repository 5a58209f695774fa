"""Refinement of the extracted mesh through static Jacobian offsets.

The marching-cubes mesh M_0 = (V_0, F) is deformed as ``V_s = Poisson(V_0, F, I + ΔJ_s)``
with one 3×3 offset per face, ΔJ_s starting at 0 (so the refined mesh starts exactly at
V_0). The mesh is rasterized, the color field inherited from NeuS is looked up at the
visible surface points, and the image is scored by the stage's guidance; ``L_dof`` keeps
surface samples close to where they started.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from textmesh4d.config import param
from textmesh4d.geometry.poisson import PoissonSolver
from textmesh4d.render.antialias import antialias
from textmesh4d.render.camera import Cameras
from textmesh4d.render.rasterizer import edge_topology, interpolate_fragments, rasterize
from textmesh4d.static.neus import NeuS


@dataclass
class RefineConfig:
    """Jacobian refinement of the extracted mesh."""

    steps: int = param(1000, ge=0)
    """Optimization steps (0: keep the marching-cubes mesh)."""
    lr: float = param(1e-3, gt=0)
    """Adam learning rate of the static offsets ΔJ_s."""
    color_lr: float = param(1e-4, ge=0)
    """Adam learning rate of the inherited color network (0: frozen)."""
    lambda_3d: float = param(0.5, ge=0)
    """Weight of the multi-view (3-D aware) score distillation."""
    lambda_2d: float = param(0.5, ge=0)
    """Weight of the single-image score distillation."""
    lambda_dof: float = param(0.1, ge=0)
    """λ0: weight of the displacement loss (1/N)‖V_s − V_0‖² on surface samples."""
    dof_samples: int = param(4096, ge=1)
    """Surface samples of the displacement loss (drawn once)."""


@dataclass
class MeshRender:
    """A rasterized mesh colored by the color field."""

    rgb: Tensor
    """(B,H,W,3) color over the background, antialiased at silhouettes."""
    alpha: Tensor
    """(B,H,W,1) coverage, antialiased."""
    points: Tensor
    """(B,H,W,3) surface point seen at each pixel (0 in the background)."""


def render_color_field(
    vertices: Tensor,
    faces: Tensor,
    cameras: Cameras,
    field: NeuS,
    background: Tensor,
    *,
    topology: Tensor | None = None,
) -> MeshRender:
    """Rasterize ``vertices`` (V,3) / ``faces`` (F,3) and color each pixel by ``field.color``.

    ``background`` is (3,), (B,3) or (B,H,W,3). The color field is evaluated only at the
    covered pixels; silhouettes are antialiased, so the image is differentiable w.r.t. the
    vertices there too.
    """
    cams = cameras.to(dtype=vertices.dtype)
    pos = cams.transform_points(vertices)  # (B,V,4)
    frags = rasterize(pos, faces, cams.resolution, near=cams.near, far=cams.far)
    points = interpolate_fragments(vertices, frags, faces)  # (N,3)
    color = field.color(points) if len(points) else points.new_zeros((0, 3))
    b, (h, w) = len(cams), cams.resolution
    bg = background.to(vertices)
    bg = bg.reshape(-1, 1, 1, 3) if bg.ndim == 2 else bg
    bg = bg.expand(b, h, w, 3)
    mask = frags.mask
    rgb = frags.scatter(color) + (1.0 - mask) * bg
    topology = edge_topology(faces) if topology is None else topology
    blended = antialias(torch.cat([rgb, mask], -1), frags, pos, faces, topology=topology)
    return MeshRender(blended[..., :3], blended[..., 3:], frags.scatter(points))


class JacobianRefiner(nn.Module):
    """The static offsets ΔJ_s (F,3,3) of a rest mesh and the Poisson solve back to vertices."""

    def __init__(
        self, vertices: Tensor, faces: Tensor, solver: PoissonSolver | None = None
    ) -> None:
        super().__init__()
        self.register_buffer("rest_vertices", vertices.detach().clone())
        self.register_buffer("faces", faces.detach().clone())
        self.solver = solver if solver is not None else PoissonSolver(vertices.detach(), faces)
        self.offsets = nn.Parameter(
            torch.zeros(faces.shape[0], 3, 3, dtype=vertices.dtype, device=vertices.device)
        )
        self.register_buffer("topology", edge_topology(faces), persistent=False)

    def static_jacobians(self) -> Tensor:
        """J^s = I + ΔJ_s, (F,3,3)."""
        return torch.eye(3, dtype=self.offsets.dtype, device=self.offsets.device) + self.offsets

    def vertices(self) -> Tensor:
        """V_s = Poisson(V_0, F, J^s), (V,3)."""
        return self.solver.solve(self.static_jacobians())
