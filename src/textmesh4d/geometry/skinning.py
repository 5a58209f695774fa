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


def heat_skinning_weights(
    vertices: Tensor,
    faces: Tensor,
    handles: Tensor,
    falloff: float = 1.0,
    max_influences: int = 4,
) -> Tensor:
    """Smooth skinning weights (V,K) over K handle vertices by heat diffusion on the mesh.

    With ``M`` the lumped (barycentric) vertex areas and ``L`` the cotangent Laplacian
    (:func:`~textmesh4d.geometry.operators.cotangent_laplacian`, PSD) of the mesh,

        (M + t·L) u_k = δ_k,   t = (falloff · s)²,   s = sqrt(area / K)

    for every handle k (δ_k: 1 at the handle's vertex): one implicit heat step of time t
    from a unit of heat at the handle, so ``u_k`` falls off over a surface distance of
    about ``sqrt(t) = falloff · s``, ``s`` the spacing of K evenly spread handles (each
    ``u_k`` integrates to 1: ``1ᵀ M u_k = 1``). One sparse LU factorization of
    ``M + t·L`` serves all K right-hand sides. Then per vertex: clamp at 0 (obtuse
    triangles can make ``L`` lose its sign pattern), keep the ``max_influences`` largest,
    divide by their sum. A vertex no heat reaches (a connected component without a handle)
    is bound with weight 1 to the nearest handle in space. The result is nonnegative,
    each row sums to 1 (a partition of unity) and has at most ``max_influences`` nonzeros.

    Args:
        vertices: (V,3) rest positions. faces: (F,3) long.
        handles: (K,) long vertex indices of the handles (distinct).
        falloff: ``sqrt(t)`` in units of the handle spacing ``s`` (> 0).
        max_influences: nonzero weights kept per vertex (≥ 1).

    Returns:
        (V,K) dense weights in the vertices' dtype and device (computed in float64 on the CPU).
    """
    import numpy as np
    import scipy.sparse
    import scipy.sparse.linalg

    from textmesh4d.geometry.operators import face_areas, stiffness_entries, vertex_areas

    if falloff <= 0 or max_influences < 1:
        raise MeshError(
            f"falloff must be > 0 and max_influences >= 1, got {falloff}, {max_influences}"
        )
    if handles.ndim != 1 or handles.numel() == 0:
        raise MeshError(
            f"handles must be a non-empty (K,) index tensor, got {tuple(handles.shape)}"
        )
    num_vertices, k = vertices.shape[0], handles.numel()
    idx = handles.detach().cpu().long()
    if int(idx.min()) < 0 or int(idx.max()) >= num_vertices or idx.unique().numel() != k:
        raise MeshError(f"handles must be {k} distinct vertex indices in [0, {num_vertices})")
    v64, f = vertices.detach().cpu().double(), faces.detach().cpu().long()
    area = float(face_areas(v64, f).sum())
    if not area > 0:
        raise MeshError("cannot diffuse heat on a mesh whose total area is zero")
    t = (falloff * (area / k) ** 0.5) ** 2
    rows, cols, vals = stiffness_entries(v64, f)
    lap = scipy.sparse.csc_matrix(
        (vals.numpy(), (rows.numpy(), cols.numpy())), shape=(num_vertices, num_vertices)
    )
    mass = vertex_areas(v64, f).numpy()
    # an unreferenced vertex has no area: a unit mass keeps the system regular
    mass = np.where(mass > 0, mass, area / num_vertices)
    system = (scipy.sparse.diags(mass) + t * lap).tocsc()
    rhs = np.zeros((num_vertices, k))
    rhs[idx.numpy(), np.arange(k)] = 1.0
    heat = torch.from_numpy(scipy.sparse.linalg.splu(system).solve(rhs)).clamp_min(0.0)
    keep = min(max_influences, k)
    top, which = heat.topk(keep, dim=1)
    sparse = torch.zeros_like(heat).scatter_(1, which, top)
    total = sparse.sum(1, keepdim=True)
    cold = total[:, 0] <= 0
    if bool(cold.any()):
        nearest = torch.cdist(v64[cold], v64[idx]).argmin(1)
        sparse[cold] = torch.nn.functional.one_hot(nearest, k).double()
        total[cold] = 1.0
    return (sparse / total).to(dtype=vertices.dtype, device=vertices.device)
