"""Var-B of the paper's ablation: vertex displacements through a rig of rigid handles.

The paper describes Var-B only as "an intermediate rigging structure applied to vertex
displacements"; this is the standard reading, ours:

- K handles: vertices of the canonical mesh picked by farthest-point sampling
  (:func:`~textmesh4d.geometry.sampling.farthest_point_sampling`);
- skinning weights w (V,K), computed once: normalized heat diffusion from each handle on
  the canonical mesh's cotangent Laplacian, sparse, nonnegative, a partition of unity
  (:func:`~textmesh4d.geometry.skinning.heat_skinning_weights`, formula there);
- per frame i and handle k a rigid motion about the handle's rest position p_k: a
  rotation R_ik (6D parameters, :func:`~textmesh4d.geometry.jacobian_field.rotation_6d_to_matrix`)
  and a translation t_ik, blended by linear blend skinning::

      V_i[v] = Σ_k w_vk (R_ik (V_s[v] − p_k) + p_k + t_ik)

  (:func:`~textmesh4d.geometry.skinning.linear_blend_skinning`, evaluated as the
  displacement ``Σ_k w_vk ((R_ik − I)(V_s[v] − p_k) + t_ik)`` added to V_s, equal since
  the weights sum to 1). Identity rotations and zero translations give V_s bit for bit.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from textmesh4d.errors import ConfigError
from textmesh4d.geometry.jacobian_field import matrix_to_rotation_6d, rotation_6d_to_matrix
from textmesh4d.geometry.sampling import farthest_point_sampling
from textmesh4d.geometry.skinning import heat_skinning_weights, linear_blend_skinning


class RigDeformation(nn.Module):
    """Per-frame rigid handle motions blended over a canonical mesh (module docstring).

    Args:
        vertices: (V,3) canonical positions V_s; parameters take their dtype and device.
        faces: (F,3) long.
        num_frames: L ≥ 1.
        num_handles: K (at most V).
        falloff: heat-diffusion falloff in handle spacings (see ``heat_skinning_weights``).
        max_influences: nonzero weights per vertex.

    Buffers (saved in ``state_dict``): ``rest`` (V,3), ``handles`` (K,) vertex indices,
    ``pivots`` (K,3) their rest positions, ``weights`` (V,K). Parameters: ``rotations``
    (L,K,6), ``translations`` (L,K,3), identity and zero at construction.
    """

    def __init__(
        self,
        vertices: Tensor,
        faces: Tensor,
        num_frames: int,
        num_handles: int,
        *,
        falloff: float = 1.0,
        max_influences: int = 4,
    ) -> None:
        super().__init__()
        if num_frames < 1:
            raise ConfigError(f"num_frames must be at least 1, got {num_frames}")
        if not 1 <= num_handles <= vertices.shape[0]:
            raise ConfigError(
                f"rig_handles must lie in [1, {vertices.shape[0]}] (the vertex count), got {num_handles}"
            )
        rest = vertices.detach().clone()
        handles = farthest_point_sampling(rest, num_handles)
        weights = heat_skinning_weights(rest, faces, handles, falloff, max_influences)
        self.register_buffer("rest", rest)
        self.register_buffer("handles", handles)
        self.register_buffer("pivots", rest[handles].clone())
        self.register_buffer("weights", weights)
        eye = matrix_to_rotation_6d(torch.eye(3, dtype=rest.dtype, device=rest.device))
        self.rotations = nn.Parameter(eye.repeat(num_frames, num_handles, 1))
        self.translations = nn.Parameter(rest.new_zeros(num_frames, num_handles, 3))

    @property
    def num_frames(self) -> int:
        return self.rotations.shape[0]

    @property
    def num_handles(self) -> int:
        return self.rotations.shape[1]

    def rotation_matrices(self) -> Tensor:
        """R_ik (L,K,3,3) from the 6D parameters."""
        return rotation_6d_to_matrix(self.rotations)

    def forward(self) -> Tensor:
        """Frames (L,V,3): every vertex moved by its blend of the handles' rigid motions."""
        return self.frames_of(self.rotations, self.translations)

    def frames_of(self, rotations: Tensor, translations: Tensor) -> Tensor:
        """Frames (W,V,3) of handle motions ``rotations (W,K,6)``, ``translations (W,K,3)``."""
        rot = rotation_6d_to_matrix(rotations)
        # As a displacement from the rest: since Σ_k w_vk = 1,
        #   Σ_k w_vk (R (v − p) + p + t) = v + Σ_k w_vk ((R − I) v + t − (R − I) p),
        # which is LBS with the linear maps R − I; identity gives V_s bit for bit.
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
        turn = rot - eye
        shift = translations - (turn @ self.pivots[..., None])[..., 0]
        return self.rest + linear_blend_skinning(self.rest, self.weights, turn, shift)
