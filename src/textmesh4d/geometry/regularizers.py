"""Regularizers of the dynamic stage: G-SR, ARAP (L-SR), temporal smoothness and dof.

The formulas are those of DESIGN.md; each function is pure, vectorized over frames,
faces and vertices, and computes on the device and in the dtype of its inputs. The loss
weights (λ1..λ4) are applied by the stage that sums the losses, not here.

- :func:`gsr_loss` — the global semantic regularizer on per-face Jacobians,
  ``Σ_i Σ_j exp(‖Ĵ_ij − J^s_j‖_F) · ‖Ĵ_ij − J^s_j‖_F``.
- :func:`arap_energy` / :class:`ArapRegularizer` — the local semantic regularizer, the
  as-rigid-as-possible energy ``Σ_i Σ_j Σ_{k∈N(j)} w_jk ‖(v_j^i − v_k^i) − R_j (v_j^s − v_k^s)‖²``
  with cotangent weights of the canonical mesh and SVD-optimal rotations.
- :func:`smoothness_loss` / :func:`offset_smoothness_loss` — first differences in time of
  Jacobians and rigid parameters, or of vertex offsets, along a chain of frames.
- :func:`dof_loss` — squared displacement of surface samples from the rest surface.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from textmesh4d.errors import MeshError
from textmesh4d.geometry.operators import edge_cotangent_weights
from textmesh4d.geometry.sampling import interpolate_points


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise MeshError(message)


def safe_frobenius_norm(matrices: Tensor) -> Tensor:
    """Frobenius norms (...) of ``matrices: (..., 3, 3)`` with a zero gradient at 0.

    ``‖X‖_F`` has no derivative at ``X = 0`` (autograd would give 0/0 = NaN); there the
    norm's value is exactly 0 and its gradient is taken as 0, the minimum-norm
    subgradient. Away from 0 value and gradient are the exact ones.
    """
    squared = (matrices * matrices).sum(dim=(-2, -1))
    positive = squared > 0
    # The inner where keeps sqrt's backward away from 0 on the masked entries.
    root = torch.where(positive, squared, torch.ones_like(squared)).sqrt()
    return torch.where(positive, root, torch.zeros_like(squared))


def gsr_loss(
    jacobians: Tensor,
    static_jacobians: Tensor,
    reduction: Literal["sum", "mean"] = "sum",
) -> Tensor:
    """Global semantic regularizer (G-SR): scalar ``Σ_i Σ_j exp(d_ij)·d_ij``, ``d_ij = ‖Ĵ_ij − J^s_j‖_F``.

    ``jacobians: (L,F,3,3)`` the per-frame Jacobians Ĵ_i, ``static_jacobians: (F,3,3)`` the
    canonical J^s. ``reduction="sum"`` is the formula as written (the paper's λ1 = 0.1
    goes with it); ``"mean"`` divides by ``L·F``. The gradient is finite everywhere and 0
    at ``Ĵ = J^s`` (see :func:`safe_frobenius_norm`).
    """
    _require(
        jacobians.ndim == 4 and jacobians.shape[-2:] == (3, 3),
        f"jacobians must be (L,F,3,3), got {tuple(jacobians.shape)}",
    )
    _require(
        static_jacobians.shape == jacobians.shape[1:],
        f"static_jacobians must be (F,3,3) = {tuple(jacobians.shape[1:])}, "
        f"got {tuple(static_jacobians.shape)}",
    )
    distance = safe_frobenius_norm(jacobians - static_jacobians.to(jacobians))  # (L,F)
    terms = torch.exp(distance) * distance
    return terms.sum() if reduction == "sum" else terms.mean()


def _half_edges(edges: Tensor, weights: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Both directions of every undirected edge: sources (2E,), targets (2E,), weights (2E,)."""
    source = torch.cat([edges[:, 0], edges[:, 1]])
    target = torch.cat([edges[:, 1], edges[:, 0]])
    return source, target, torch.cat([weights, weights])


def _det3(m: Tensor) -> Tensor:
    """Determinants (...) of ``m: (..., 3, 3)`` by the triple product (cheaper than an LU)."""
    return (torch.linalg.cross(m[..., 0, :], m[..., 1, :]) * m[..., 2, :]).sum(-1)


def arap_rotations(frames: Tensor, rest: Tensor, edges: Tensor, weights: Tensor) -> Tensor:
    """Per-vertex optimal rotations (L,V,3,3) of ``frames: (L,V,3)`` relative to ``rest: (V,3)``.

    ``edges: (E,2)`` undirected, ``weights: (E,)``. For vertex ``j`` and frame ``i``,
    ``S_j = Σ_k w_jk e_s e_iᵀ`` with ``e_s = v_j^s − v_k^s``, ``e_i = v_j^i − v_k^i``;
    ``S_j = U Σ Wᵀ`` gives ``R_j = W Uᵀ``, the rotation maximizing ``tr(R S_j)``. When
    ``det(W Uᵀ) < 0`` the column of ``U`` of the smallest singular value changes sign, so
    ``R_j`` is a proper rotation (the best one in SO(3)). Computed without autograd, in at
    least float32; returned in the frames' dtype.
    """
    work = torch.promote_types(frames.dtype, torch.float32)
    with torch.no_grad():
        source, target, w = _half_edges(edges, weights.to(work))
        rest_w = rest.to(work)
        frames_w = frames.detach().to(work)
        e_rest = rest_w[source] - rest_w[target]  # (H,3)
        e_frame = frames_w[:, source] - frames_w[:, target]  # (L,H,3)
        outer = (w[:, None] * e_rest)[None, :, :, None] * e_frame[:, :, None, :]  # (L,H,3,3)
        covariance = torch.zeros(
            frames.shape[0], rest.shape[0], 3, 3, dtype=work, device=frames.device
        ).index_add_(1, source, outer)
        u, _, vh = torch.linalg.svd(covariance)
        # det(W Uᵀ) = det(W)·det(U) = ±1 for orthogonal factors, so its sign is never 0.
        sign = torch.sign(_det3(vh) * _det3(u))
        u = torch.cat([u[..., :2], u[..., 2:] * sign[..., None, None]], dim=-1)
        rotations = vh.mT @ u.mT
    return rotations.to(frames.dtype)


def arap_energy(
    frames: Tensor,
    rest: Tensor,
    edges: Tensor,
    weights: Tensor,
    reduction: Literal["sum", "none"] = "sum",
) -> Tensor:
    """ARAP energy of ``frames: (L,V,3)`` against ``rest: (V,3)``: scalar, or (L,) for ``"none"``.

    ``Σ_i Σ_j Σ_{k∈N(j)} w_jk ‖(v_j^i − v_k^i) − R_j (v_j^s − v_k^s)‖²`` over the undirected
    ``edges: (E,2)`` with ``weights: (E,)``; each edge enters twice, once from each end,
    with that end's rotation. The rotations (:func:`arap_rotations`) are constants for
    autograd (the local step of local–global ARAP). Because they minimize the energy for
    the current frames, this gradient equals the gradient of ``min_R E`` (envelope
    theorem); detaching only skips the SVD's backward, which is unstable for repeated
    singular values (flat neighbourhoods).
    """
    _require(
        frames.ndim == 3 and frames.shape[1:] == rest.shape and rest.shape[-1] == 3,
        f"frames must be (L,V,3) with V = {rest.shape[0]}, got {tuple(frames.shape)}",
    )
    _require(
        edges.ndim == 2 and edges.shape[1] == 2 and weights.shape == edges.shape[:1],
        f"edges (E,2) and weights (E,) disagree: {tuple(edges.shape)}, {tuple(weights.shape)}",
    )
    rotations = arap_rotations(frames, rest, edges, weights)  # (L,V,3,3)
    source, target, w = _half_edges(edges, weights.to(frames.dtype))
    rest_f = rest.to(frames.dtype)
    e_rest = rest_f[source] - rest_f[target]  # (H,3)
    e_frame = frames[:, source] - frames[:, target]  # (L,H,3)
    rotated = (rotations[:, source] @ e_rest[None, :, :, None]).squeeze(-1)  # (L,H,3)
    residual = e_frame - rotated
    per_frame = ((residual * residual).sum(-1) * w).sum(-1)  # (L,)
    return per_frame if reduction == "none" else per_frame.sum()


class ArapRegularizer:
    """ARAP (L-SR) energy against one canonical mesh; built once, evaluated every step.

    Holds the canonical positions, the undirected edges and their cotangent weights
    ``w_jk = (cot α_jk + cot β_jk)/2`` (boundary edges ``cot α/2``), computed once.
    Obtuse angles give negative weights. With negative weights the energy is no longer a
    sum of non-negative terms: it can drop below 0 and is not bounded below under
    stretching of those edges. ``clamp_negative=True`` (the default) therefore sets them
    to 0, which keeps the energy ≥ 0 with its minimum exactly at the rigid motions; on a
    mesh whose cotangent weights are all non-negative (e.g. a Delaunay mesh) it changes
    nothing. ``clamp_negative=False`` keeps the exact cotangent weights.
    """

    def __init__(self, vertices: Tensor, faces: Tensor, *, clamp_negative: bool = True) -> None:
        """``vertices: (V,3)`` float and ``faces: (F,3)`` long of the canonical mesh."""
        _require(
            vertices.ndim == 2 and vertices.shape[-1] == 3,
            f"vertices must be (V,3), got {tuple(vertices.shape)}",
        )
        rest = vertices.detach()
        edges, weights = edge_cotangent_weights(rest, faces)
        self.rest: Tensor = rest
        """(V,3) canonical positions."""
        self.edges: Tensor = edges
        """(E,2) long undirected edges, each sorted."""
        self.weights: Tensor = weights.clamp_min(0.0) if clamp_negative else weights
        """(E,) cotangent weights, negative ones clamped to 0 when ``clamp_negative``."""

    def _on(self, frames: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return (
            self.rest.to(device=frames.device, dtype=frames.dtype),
            self.edges.to(frames.device),
            self.weights.to(device=frames.device, dtype=frames.dtype),
        )

    def rotations(self, frames: Tensor) -> Tensor:
        """Per-vertex optimal rotations (L,V,3,3) of ``frames: (L,V,3)``."""
        return arap_rotations(frames, *self._on(frames))

    def per_frame(self, frames: Tensor) -> Tensor:
        """ARAP energy of each frame, (L,), of ``frames: (L,V,3)``."""
        return arap_energy(frames, *self._on(frames), reduction="none")

    def __call__(self, frames: Tensor) -> Tensor:
        """Total ARAP energy (scalar) of ``frames: (L,V,3)``, summed over frames."""
        return arap_energy(frames, *self._on(frames))


def smoothness_loss(
    jacobians: Tensor, translations: Tensor, rotations: Tensor, count: int | None = None
) -> Tensor:
    """Temporal smoothness, scalar:
    ``1/n Σ_i (‖Ĵ_i − Ĵ_{i+1}‖₁/|F| + ‖t_i − t_{i+1}‖₁ + ‖r_i − r_{i+1}‖₁)``.

    ``jacobians: (L,F,3,3)``, ``translations: (L,3)``, ``rotations: (L,R)`` (the rotation
    parameters, e.g. R = 6 for the 6D representation) of a chain of L frames, summed over
    its L−1 consecutive pairs. ``‖·‖₁`` is the sum of absolute entries. ``n = count``, by
    default L−1 (the mean over the pairs); a window's chain of a longer clip passes the
    clip's pair count, and a loop's chain repeats its first frame at the end (the pair
    L−1 → 0). A single frame has nothing to compare: the loss is 0.
    """
    _require(
        jacobians.ndim == 4 and jacobians.shape[-2:] == (3, 3),
        f"jacobians must be (L,F,3,3), got {tuple(jacobians.shape)}",
    )
    num_frames, num_faces = jacobians.shape[:2]
    _require(
        translations.shape == (num_frames, 3),
        f"translations must be ({num_frames},3), got {tuple(translations.shape)}",
    )
    _require(
        rotations.ndim == 2 and rotations.shape[0] == num_frames,
        f"rotations must be ({num_frames},R), got {tuple(rotations.shape)}",
    )
    if num_frames < 2:
        return jacobians.new_zeros(())
    jacobian_term = (jacobians[1:] - jacobians[:-1]).abs().sum() / num_faces
    translation_term = (translations[1:] - translations[:-1]).abs().sum()
    rotation_term = (rotations[1:] - rotations[:-1]).abs().sum()
    return (jacobian_term + translation_term + rotation_term) / (
        num_frames - 1 if count is None else count
    )


def offset_smoothness_loss(offsets: Tensor, count: int | None = None) -> Tensor:
    """``1/n Σ_i ‖O_i − O_{i+1}‖₁ / |V|`` of per-vertex offsets ``(L,V,3)`` of a chain of frames.

    ``n = count``, by default L−1 (see :func:`smoothness_loss`); 0 for one frame.
    """
    _require(offsets.ndim == 3, f"offsets must be (L,V,3), got {tuple(offsets.shape)}")
    if offsets.shape[0] < 2:
        return offsets.new_zeros(())
    pairs = offsets.shape[0] - 1 if count is None else count
    return (offsets[1:] - offsets[:-1]).abs().sum() / (offsets.shape[1] * pairs)


def dof_loss(
    frames: Tensor, rest: Tensor, faces: Tensor, face_index: Tensor, barycentric: Tensor
) -> Tensor:
    """Displacement loss, scalar: the mean over frames of ``(1/N) Σ_n ‖p_n^i − p_n^s‖²``.

    ``frames: (L,V,3)`` (or (V,3), one frame), ``rest: (V,3)``, ``faces: (F,3)``; the N
    surface samples ``face_index: (N,)``, ``barycentric: (N,3)`` (from
    :func:`~textmesh4d.geometry.sampling.sample_surface`) are evaluated on each frame and
    on the rest mesh. A uniform translation ``d`` gives ``‖d‖²``.
    """
    _require(
        frames.shape[-2:] == rest.shape and rest.ndim == 2 and rest.shape[-1] == 3,
        f"frames must be (L,V,3) with V = {rest.shape[0]}, got {tuple(frames.shape)}",
    )
    moved = interpolate_points(frames, faces, face_index, barycentric)  # (L,N,3)
    still = interpolate_points(rest.to(frames), faces, face_index, barycentric)  # (N,3)
    return ((moved - still) ** 2).sum(-1).mean()
