"""Linear blend skinning (LBS): vertices moved by a weighted blend of per-handle rigid motions.

A rig of K handles (bones) moves each rest vertex v (V,3) by

    v_i = Σ_k w_vk · (R_ik · v + t_ik)

with per-vertex weights w (V,K) (nonnegative, each row summing to 1) and, per frame i and
handle k, a rotation R_ik (3,3) and a translation t_ik (3,). The transforms act on rest
(bind-pose) positions: identity rotations and zero translations give back the rest mesh.

The same function serves the dynamic stage's rigged deformation (Var-B of the paper's
ablation) and the rig exporters, which check a file read back against it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from textmesh4d.errors import MeshError


def linear_blend_skinning(
    rest: Tensor, weights: Tensor, rotations: Tensor, translations: Tensor
) -> Tensor:
    """Skinned positions ``(..., V, 3)`` of ``rest`` under per-handle rigid transforms.

    Args:
        rest: (V,3) bind-pose vertices.
        weights: (V,K) dense skinning weights (sparse rows are fine as zeros).
        rotations: (..., K, 3, 3) rotation of each handle (any leading frame dims).
        translations: (..., K, 3) translation of each handle.

    Returns:
        (..., V, 3) with ``out[..., v, :] = Σ_k weights[v, k] (rotations[..., k] @ rest[v] + translations[..., k])``.
    """
    if rest.ndim != 2 or rest.shape[-1] != 3:
        raise MeshError(f"rest vertices must be (V,3), got {tuple(rest.shape)}")
    if weights.ndim != 2 or weights.shape[0] != rest.shape[0]:
        raise MeshError(
            f"skinning weights must be (V,K) with V={rest.shape[0]}, got {tuple(weights.shape)}"
        )
    k = weights.shape[1]
    if rotations.shape[-3:] != (k, 3, 3) or translations.shape[-2:] != (k, 3):
        raise MeshError(
            f"{k} handles need rotations (...,{k},3,3) and translations (...,{k},3), got "
            f"{tuple(rotations.shape)} and {tuple(translations.shape)}"
        )
    # each handle's motion of every vertex: (..., K, V, 3), then blended over K
    moved = torch.einsum("...kij,vj->...kvi", rotations, rest) + translations.unsqueeze(-2)
    return torch.einsum("vk,...kvi->...vi", weights, moved)
