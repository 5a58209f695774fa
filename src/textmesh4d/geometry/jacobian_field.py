"""The Jacobian Deformation Field (JDF): a mesh sequence parameterized per face.

Parameters (all zero-effect at initialization):

- ``static_offsets`` ΔJ_s (F,3,3): J^s = I + ΔJ_s, the static Jacobians;
- ``frame_offsets`` ΔJ_i (L,F,3,3): Ĵ_i = J^s + ΔJ_i, the Jacobians of frame i;
- ``rotations`` r_i (L,6): frame i's rotation R_i in the continuous 6D parameterization
  (the first two columns of R_i, Gram–Schmidt orthonormalized);
- ``translations`` t_i (L,3).

Outputs, all from one Poisson solve against the rest mesh (V, F) given to the constructor:

    V_s = Poisson(J^s)                     the static (canonical) vertices
    V_i = R_i (Poisson(Ĵ_i) − c) + c + t_i  frame i

Jacobians follow :mod:`textmesh4d.geometry.poisson` (``J[f] @ rest edge = deformed edge``).
The rotation centre c is the rest mesh's area-weighted centroid. Every Poisson solution
keeps that centroid (the solver restores each component's area-weighted centroid), so
R_i turns each frame about its own centroid and t_i alone moves it.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from textmesh4d.errors import ConfigError, MeshError
from textmesh4d.geometry import operators
from textmesh4d.geometry.poisson import PoissonSolver


def rotation_6d_to_matrix(d6: Tensor) -> Tensor:
    """Rotation matrices (...,3,3) from 6D vectors (...,6) (Zhou et al., CVPR 2019).

    The two 3-vectors are Gram–Schmidt orthonormalized into the first two columns; the
    third is their cross product. Continuous and surjective onto SO(3).
    """
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = nn.functional.normalize(a1, dim=-1)
    b2 = nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.linalg.cross(b1, b2)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rotation_6d(matrix: Tensor) -> Tensor:
    """6D vectors (...,6) of rotation matrices (...,3,3): their first two columns."""
    return torch.cat([matrix[..., :, 0], matrix[..., :, 1]], dim=-1)


class JacobianDeformationField(nn.Module):
    """Static and per-frame Jacobian offsets plus per-frame rigid motions of one mesh.

    Args:
        vertices: (V,3) float rest positions; the parameters take their dtype and device.
        faces: (F,3) long.
        num_frames: L ≥ 1.
        solver: a :class:`PoissonSolver` of the same rest mesh to reuse; built if omitted.
            The solver is not a sub-module: build the field on the device it will run on.
    """

    def __init__(
        self,
        vertices: Tensor,
        faces: Tensor,
        num_frames: int,
        *,
        solver: PoissonSolver | None = None,
    ) -> None:
        super().__init__()
        if num_frames < 1:
            raise ConfigError(f"num_frames must be at least 1, got {num_frames}")
        if solver is None:
            solver = PoissonSolver(vertices, faces)
        elif solver.num_vertices != vertices.shape[0] or solver.num_faces != faces.shape[0]:
            raise MeshError(
                f"the Poisson solver was built for {solver.num_vertices} vertices and "
                f"{solver.num_faces} faces, not {vertices.shape[0]} and {faces.shape[0]}"
            )
        self.solver = solver
        dtype, device = vertices.dtype, vertices.device
        num_faces = faces.shape[0]
        self.register_buffer("rest_vertices", vertices.detach().clone())
        self.register_buffer("faces", faces.detach().clone().long())
        weights = operators.vertex_areas(vertices.detach().double(), faces)
        if not weights.sum() > 0:  # no area at all: fall back to the vertex mean
            weights = torch.ones_like(weights)
        centre = (weights[:, None] * vertices.detach().double()).sum(0) / weights.sum()
        self.register_buffer("centre", centre.to(dtype))

        self.static_offsets = nn.Parameter(torch.zeros(num_faces, 3, 3, dtype=dtype, device=device))
        self.frame_offsets = nn.Parameter(
            torch.zeros(num_frames, num_faces, 3, 3, dtype=dtype, device=device)
        )
        identity_6d = matrix_to_rotation_6d(torch.eye(3, dtype=dtype, device=device))
        self.rotations = nn.Parameter(identity_6d.repeat(num_frames, 1))
        self.translations = nn.Parameter(torch.zeros(num_frames, 3, dtype=dtype, device=device))

    @property
    def num_frames(self) -> int:
        return self.frame_offsets.shape[0]

    def static_jacobians(self) -> Tensor:
        """J^s = I + ΔJ_s (F,3,3)."""
        eye = torch.eye(3, dtype=self.static_offsets.dtype, device=self.static_offsets.device)
        return eye + self.static_offsets

    def frame_jacobians(self) -> Tensor:
        """Ĵ_i = J^s + ΔJ_i (L,F,3,3)."""
        return self.static_jacobians()[None] + self.frame_offsets

    def rotation_matrices(self) -> Tensor:
        """R_i (L,3,3) from the 6D parameters."""
        return rotation_6d_to_matrix(self.rotations)

    def rigid(self, points: Tensor) -> Tensor:
        """Apply frame i's rigid motion to ``points[i]``: (L,V,3) → (L,V,3), about ``centre``."""
        return _rigid(points, self.centre, self.rotations, self.translations)

    def static_vertices(self) -> Tensor:
        """V_s = Poisson(J^s) (V,3)."""
        return self.solver.solve(self.static_jacobians())

    def forward(self) -> tuple[Tensor, Tensor]:
        """(V_s (V,3), frames (L,V,3)) from a single solve of J^s and all Ĵ_i together."""
        static = self.static_jacobians()[None]
        solved = self.solver.solve(torch.cat([static, static + self.frame_offsets]))
        return solved[0], self.rigid(solved[1:])

    def frames_of(self, offsets: Tensor, rotations: Tensor, translations: Tensor) -> Tensor:
        """Frames (W,V,3) of W frames' Jacobian offsets ``offsets (W,F,3,3)``, 6D rotations
        ``rotations (W,6)`` and ``translations (W,3)`` (e.g. a window's gathered
        parameters): one solve of the W right-hand sides J^s + ΔJ_i (not J^s's: V_s is
        fixed)."""
        solved = self.solver.solve(self.static_jacobians()[None] + offsets)
        return _rigid(solved, self.centre, rotations, translations)


def _rigid(points: Tensor, centre: Tensor, rotations: Tensor, translations: Tensor) -> Tensor:
    """``points (W,V,3)`` of W frames, each turned by its 6D rotation ``rotations (W,6)``
    about ``centre (3,)`` and moved by ``translations (W,3)``."""
    local = points - centre
    return local @ rotation_6d_to_matrix(rotations).transpose(1, 2) + centre + translations[:, None]
