"""Discrete differential operators on triangle meshes (piecewise-linear finite elements).

Every function takes ``vertices: (V,3) float`` (any float dtype, any device) and
``faces: (F,3) long`` and returns tensors on the inputs' device, in the vertices' dtype.

Conventions
-----------
- A face is *degenerate* when twice its area is at most ``eps · ℓ²`` (``eps`` the dtype's
  machine epsilon, ``ℓ`` its longest edge), i.e. its largest angle's sine is at rounding
  level. Degenerate faces get zero normals, zero cotangents and zero gradients, so they
  drop out of every operator instead of producing NaN or Inf.
- The gradient operator ``G`` is (3F, V): row ``3f + k`` is ∂/∂x_k on face ``f``, so for a
  vertex function ``u: (V,)`` the gradient on face ``f`` is ``(G @ u)[3f:3f+3]``. Applied
  to the rest positions ``(V,3)`` it gives, per face, the 3×3 block ``(G @ V)[3f:3f+3]``
  whose entry ``[k, c]`` is ∂x_c/∂x_k: the tangent projector ``I − n nᵀ``.
- The cotangent Laplacian is ``L = Gᵀ M G`` with ``M`` the face areas (each repeated for
  the three rows of a face): symmetric positive semi-definite, zero row sums, equal to
  ``−cotmatrix`` of libigl. Off-diagonal ``L_ij = −(cot α_ij + cot β_ij)/2``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import torch
from torch import Tensor

from textmesh4d.errors import MeshError

# Corner c of a face is opposite the edge (faces[:, c+1], faces[:, c+2]) (indices mod 3).
_NEXT = (1, 2, 0)
_PREV = (2, 0, 1)


def _corners(vertices: Tensor, faces: Tensor) -> Tensor:
    """Corner positions (F,3,3): ``[f, c]`` is the position of corner ``c`` of face ``f``."""
    return vertices[faces]


def _opposite_edges(p: Tensor) -> Tensor:
    """Edge vectors (F,3,3) opposite each corner, counter-clockwise: e_c = p_{c+2} − p_{c+1}."""
    return p[:, list(_PREV)] - p[:, list(_NEXT)]


def _cross_and_degenerate(vertices: Tensor, faces: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(corner positions (F,3,3), face cross products (F,3) = 2·area·n, degenerate mask (F,))."""
    p = _corners(vertices, faces)
    cross = torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    edges = _opposite_edges(p)
    longest_sq = (edges * edges).sum(-1).amax(-1)
    eps = torch.finfo(vertices.dtype).eps
    degenerate = torch.linalg.vector_norm(cross, dim=-1) <= eps * longest_sq
    return p, cross, degenerate


def _safe_unit(x: Tensor, valid: Tensor | None = None) -> Tensor:
    """Rows of ``x`` (N,3) scaled to unit length; zero rows (or rows not ``valid``) give 0."""
    norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    ok = norm > 0
    if valid is not None:
        ok = ok & valid[:, None]
    return torch.where(ok, x / torch.where(ok, norm, torch.ones_like(norm)), torch.zeros_like(x))


def face_areas(vertices: Tensor, faces: Tensor) -> Tensor:
    """Face areas (F,) of ``vertices: (V,3)``, ``faces: (F,3)``."""
    p = _corners(vertices, faces)
    return 0.5 * torch.linalg.vector_norm(
        torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), dim=-1
    )


def face_normals(vertices: Tensor, faces: Tensor) -> Tensor:
    """Unit face normals (F,3), right-hand rule on the corner order; degenerate faces → 0."""
    _, cross, degenerate = _cross_and_degenerate(vertices, faces)
    return _safe_unit(cross, ~degenerate)


def vertex_normals(vertices: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted unit vertex normals (V,3); a vertex with no area around it → 0."""
    _, cross, degenerate = _cross_and_degenerate(vertices, faces)
    cross = torch.where(degenerate[:, None], torch.zeros_like(cross), cross)
    # The cross product already carries the weight 2·area.
    acc = torch.zeros_like(vertices).index_add_(0, faces.reshape(-1), cross.repeat_interleave(3, 0))
    return _safe_unit(acc)


def vertex_areas(vertices: Tensor, faces: Tensor) -> Tensor:
    """Barycentric vertex areas (V,): a third of the area of every incident face."""
    third = (face_areas(vertices, faces) / 3.0).repeat_interleave(3)
    return torch.zeros(vertices.shape[0], dtype=vertices.dtype, device=vertices.device).index_add_(
        0, faces.reshape(-1), third
    )


def corner_cotangents(vertices: Tensor, faces: Tensor) -> Tensor:
    """Cotangent (F,3) of the interior angle at each corner; 0 on degenerate faces."""
    p, cross, degenerate = _cross_and_degenerate(vertices, faces)
    to_next = p[:, list(_NEXT)] - p
    to_prev = p[:, list(_PREV)] - p
    dot = (to_next * to_prev).sum(-1)  # (F,3)
    double_area = torch.linalg.vector_norm(cross, dim=-1, keepdim=True)  # |e1 × e2| = 2A
    safe = torch.where(degenerate[:, None], torch.ones_like(double_area), double_area)
    return torch.where(degenerate[:, None], torch.zeros_like(dot), dot / safe)


def _face_edges(faces: Tensor) -> Tensor:
    """The edge opposite each corner (F,3,2), endpoints sorted (i < j)."""
    e = torch.stack([faces[:, list(_NEXT)], faces[:, list(_PREV)]], -1)
    return e.sort(-1).values


def unique_edges(faces: Tensor) -> Tensor:
    """Undirected edges (E,2) long, each sorted (i < j), rows in lexicographic order."""
    return torch.unique(_face_edges(faces).reshape(-1, 2), dim=0)


def edge_cotangent_weights(vertices: Tensor, faces: Tensor) -> tuple[Tensor, Tensor]:
    """Edges (E,2) as :func:`unique_edges` and weights (E,) ``w = (cot α + cot β)/2``.

    α and β are the angles opposite the edge in its two faces; a boundary edge has one
    face and gets ``cot α / 2``; a non-manifold edge sums over all its faces.
    """
    edges, inverse = torch.unique(_face_edges(faces).reshape(-1, 2), dim=0, return_inverse=True)
    half_cot = 0.5 * corner_cotangents(vertices, faces).reshape(-1)
    weights = torch.zeros(edges.shape[0], dtype=vertices.dtype, device=vertices.device)
    return edges, weights.index_add_(0, inverse, half_cot)


def hat_gradients(vertices: Tensor, faces: Tensor) -> Tensor:
    """Gradients (F,3,3) of the linear hat functions: ``[f, c]`` = ∇φ of corner ``c`` on face ``f``.

    ∇φ_c = n × e_c / (2A) with e_c the counter-clockwise edge opposite corner c; it lies in
    the face plane and the three sum to zero. Degenerate faces → 0.
    """
    p, cross, degenerate = _cross_and_degenerate(vertices, faces)
    double_area_sq = (cross * cross).sum(-1, keepdim=True)  # (2A)²
    safe = torch.where(degenerate[:, None], torch.ones_like(double_area_sq), double_area_sq)
    # n × e / (2A) = (2A n) × e / (2A)²
    grads = torch.linalg.cross(cross[:, None].expand(-1, 3, -1), _opposite_edges(p)) / safe[:, None]
    return torch.where(degenerate[:, None, None], torch.zeros_like(grads), grads)


def gradient_operator(vertices: Tensor, faces: Tensor) -> Tensor:
    """Per-face gradient G (3F, V) as a coalesced torch sparse COO tensor.

    Row ``3f + k`` holds ∂/∂x_k on face ``f`` (see the module docstring).
    """
    grads = hat_gradients(vertices, faces)  # (F, corner, k)
    num_faces = faces.shape[0]
    rows = (3 * torch.arange(num_faces, device=faces.device)[:, None, None]
            + torch.arange(3, device=faces.device)[None, None, :]).expand(-1, 3, -1)  # fmt: skip
    cols = faces[:, :, None].expand(-1, -1, 3)
    return torch.sparse_coo_tensor(
        torch.stack([rows.reshape(-1), cols.reshape(-1)]),
        grads.reshape(-1),
        (3 * num_faces, vertices.shape[0]),
        check_invariants=False,
    ).coalesce()


def gradient_operator_scipy(vertices: Tensor, faces: Tensor) -> scipy.sparse.csr_matrix:
    """:func:`gradient_operator` as a float64 SciPy CSR matrix (3F, V), computed on the CPU."""
    g = gradient_operator(vertices.detach().cpu().double(), faces.cpu())
    i, j = g.indices().numpy()
    return scipy.sparse.csr_matrix((g.values().numpy(), (i, j)), shape=tuple(g.shape))


def stiffness_entries(vertices: Tensor, faces: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """COO entries (rows, cols, values), each (9F,), of ``L = Gᵀ M G`` before summation.

    Face ``f`` contributes ``A_f ∇φ_a · ∇φ_b`` at (faces[f,a], faces[f,b]); duplicates add up.
    """
    grads = hat_gradients(vertices, faces)
    local = face_areas(vertices, faces)[:, None, None] * grads @ grads.transpose(1, 2)  # (F,3,3)
    rows = faces[:, :, None].expand(-1, -1, 3).reshape(-1)
    cols = faces[:, None, :].expand(-1, 3, -1).reshape(-1)
    return rows, cols, local.reshape(-1)


def cotangent_laplacian(vertices: Tensor, faces: Tensor) -> Tensor:
    """Cotangent Laplacian ``L = Gᵀ M G`` (V, V), coalesced torch sparse COO, PSD."""
    rows, cols, values = stiffness_entries(vertices, faces)
    n = vertices.shape[0]
    return torch.sparse_coo_tensor(
        torch.stack([rows, cols]), values, (n, n), check_invariants=False
    ).coalesce()


def face_frames(vertices: Tensor, faces: Tensor) -> Tensor:
    """Right-handed orthonormal frames (F,3,3), one per face, as columns.

    Column 0: the unit direction of the edge from corner 0 to corner 1; column 1: the
    in-plane perpendicular ``n × t``; column 2: the unit normal ``n``. A degenerate face
    (no well-defined plane) gets the identity.
    """
    p, cross, degenerate = _cross_and_degenerate(vertices, faces)
    n = _safe_unit(cross, ~degenerate)
    t = _safe_unit(p[:, 1] - p[:, 0], ~degenerate)
    frames = torch.stack([t, torch.linalg.cross(n, t), n], -1)
    eye = torch.eye(3, dtype=vertices.dtype, device=vertices.device).expand_as(frames)
    return torch.where(degenerate[:, None, None], eye, frames)


def connected_components(faces: Tensor, num_vertices: int) -> Tensor:
    """Component label (V,) long of every vertex, connectivity through the faces' edges.

    Labels are 0..C−1, numbered in the order of each component's lowest vertex index; a
    vertex that no face references is a component of its own.
    """
    f = faces.detach().cpu().numpy().astype(np.int64)
    if f.size and (f.min() < 0 or f.max() >= num_vertices):
        raise MeshError(f"face indices must lie in [0, {num_vertices}), got [{f.min()}, {f.max()}]")
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    graph = scipy.sparse.coo_matrix(
        (np.ones(i.shape[0], dtype=np.int8), (i, j)), shape=(num_vertices, num_vertices)
    )
    _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    # Renumber by first occurrence so the numbering does not depend on SciPy's traversal.
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty_like(first)
    rank[np.argsort(first)] = np.arange(first.shape[0])
    return torch.from_numpy(rank[inverse].astype(np.int64)).to(faces.device)
