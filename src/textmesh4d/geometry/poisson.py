"""Differentiable Poisson solve: per-face Jacobians → vertex positions.

For a rest mesh (V, F) and one 3×3 matrix J_f per face, the solver returns the vertex
positions Φ (V,3) that minimize

    E(Φ) = Σ_f |f| · ‖∇_f Φ − J_f‖²_F

(after Neural Jacobian Fields), i.e. it solves the normal equations ``L Φ = Gᵀ M J`` with
G the rest mesh's per-face gradient operator, M its face areas and L = GᵀMG its cotangent
Laplacian (see :mod:`textmesh4d.geometry.operators`).

Conventions
-----------
- **Jacobian layout.** ``J[f]`` maps rest tangent vectors to deformed ones:
  ``J[f][c, k] = ∂Φ_c/∂x_k`` (rows: output coordinate, columns: rest coordinate), so
  ``J[f] @ (x_b − x_a)`` is the deformed edge for an edge (a, b) of face f. The identity
  is the rest shape. :meth:`PoissonSolver.jacobians` produces exactly this layout, and
  only the tangent part of J matters (``J n_f`` for the rest normal n_f is ignored).
- **Translation.** E is blind to a translation of each connected component. Internally
  one vertex per component is pinned (its row and column replaced by the identity), so
  the system is symmetric positive definite on single-part, multi-part and open meshes.
  Afterwards each component is translated so that its **area-weighted centroid** (weights:
  the rest mesh's barycentric vertex areas) equals the rest mesh's. Consequences:
  J = I gives back the rest vertices; a constant rotation or scale J = A gives
  ``c + A (x − c)`` per component, c the component's area-weighted centroid; for any
  vertex map Φ', ``solve(jacobians(Φ'))`` is Φ' moved to the rest centroid per component.
- **Vertices in no face** (or only in degenerate faces) are components of their own and
  keep their rest positions; the constructor warns about them.
- **Precision and devices.** Everything is assembled, factored and solved in float64 on
  the rest mesh's device; :meth:`~PoissonSolver.solve` returns the Jacobians' dtype.

Backends: ``cholespy`` (sparse Cholesky, CPU and CUDA tensors) and ``scipy`` (SuperLU in
symmetric mode on the system ordered by METIS's nested dissection, on the CPU; CUDA
inputs are copied to the CPU and back). ``auto`` is
``scipy`` on the CPU when the compiled kernels import — SuperLU's factor, its triangles
solved by a compiled kernel for all columns at once, faster than cholespy's CPU solve —
and otherwise cholespy when it is installed, falling back to scipy, with a warning, if it
fails. The
fixed products GᵀM J and MG y run, for float32/float64 CPU tensors when numba imports, in
the compiled kernels of :mod:`textmesh4d.geometry.poisson_kernels`: one pass per field batch
straight between the callers' tensors and the solve's (V, 3N) float64 columns, together with
the centring. Otherwise they run in SciPy on the CPU, one field at a time, and as torch CSR
products elsewhere.
"""

from __future__ import annotations

import importlib
import threading
import warnings
import weakref
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from textmesh4d.errors import ConfigError, MeshError
from textmesh4d.geometry import operators

Backend = Literal["auto", "cholespy", "scipy"]

# cholespy's CUDA solver accepts at most 128 right-hand sides per call.
_CUDA_MAX_RHS = 128


class _CholespyFactor:
    """Sparse Cholesky factor of an SPD matrix given as coalesced COO, on the values' device."""

    def __init__(self, n: int, rows: Tensor, cols: Tensor, values: Tensor) -> None:
        import cholespy

        solver = cholespy.CholeskySolverD(
            n,
            rows.to(torch.int32).contiguous(),
            cols.to(torch.int32).contiguous(),
            values.contiguous(),
            cholespy.MatrixType.COO,
        )
        # Held in a box that a finalizer empties at interpreter exit: a factor still alive when
        # the extension module is torn down would otherwise be reported as a leak.
        self._box = [solver]
        weakref.finalize(self, self._box.clear)
        self._max_rhs = _CUDA_MAX_RHS if values.device.type == "cuda" else None

    def solve(self, b: Tensor) -> Tensor:
        """x (n,K) with A x = b for b (n,K) float64 on the factor's device."""
        step = self._max_rhs or b.shape[1]
        x = torch.empty_like(b)
        for start in range(0, b.shape[1], step):
            chunk = b[:, start : start + step].contiguous()
            out = torch.empty_like(chunk)
            self._box[0].solve(chunk, out)
            x[:, start : start + step] = out
        return x

    def solve_into(self, b: np.ndarray, x: np.ndarray) -> np.ndarray:
        """A⁻¹ b for C-contiguous float64 NumPy arrays b, x (n,K) (CPU factor), written to and
        returned as x."""
        self._box[0].solve(b, x)
        return x


def _composed(order: np.ndarray, perm: np.ndarray) -> np.ndarray:
    """SuperLU's permutation ``perm`` of B = Q A Qᵀ ((Q b)[i] = b[order[i]]) as A's: t with
    t[order] = perm (the row form ``work[perm_r[i]] = b[i]`` and the column form
    ``x[i] = y[perm_c[i]]`` of :func:`~.poisson_kernels.lu_solve` both compose so)."""
    composed = np.empty_like(perm)
    composed[order] = perm
    return composed


def nested_dissection(matrix: scipy.sparse.spmatrix) -> np.ndarray | None:
    """METIS's nested-dissection ordering (pymetis) of a symmetric matrix's graph: ``order``
    (n,) with ``matrix[order][:, order]`` the matrix to factor; None without pymetis.

    On mesh Laplacians it leaves less fill than SuperLU's minimum degree on AᵀA+A (the
    Stanford bunny subdivided twice, 29k vertices: 1.80 M entries in L and U against
    2.39 M), so both the factorization and every solve read less."""
    try:
        import pymetis
    except ImportError:
        return None
    graph = scipy.sparse.csr_matrix(matrix, copy=True)
    graph.setdiag(0)
    graph.eliminate_zeros()
    if graph.nnz == 0:
        return None
    adjacency = pymetis.CSRAdjacency(graph.indptr, graph.indices)
    order, _ = pymetis.nested_dissection(adjacency)
    return np.asarray(order, dtype=np.int64)


class _ScipyFactor:
    """SuperLU factor of an SPD matrix (symmetric mode: diagonal pivots), ordered by nested
    dissection (:func:`nested_dissection`) when pymetis imports, else by SuperLU's minimum
    degree on AᵀA+A.

    With ``kernels`` (the compiled CPU kernels) the solves run in
    :func:`~textmesh4d.geometry.poisson_kernels.lu_solve` on the factor's triangles, all
    columns at once; otherwise in SuperLU's own solve."""

    def __init__(self, n: int, rows: Tensor, cols: Tensor, values: Tensor, kernels=None) -> None:
        matrix = scipy.sparse.csc_matrix(
            (values.cpu().numpy(), (rows.cpu().numpy(), cols.cpu().numpy())), shape=(n, n)
        )
        self._order = nested_dissection(matrix)
        if self._order is not None:  # B = Q A Qᵀ with (Q b)[i] = b[order[i]]
            matrix = scipy.sparse.csc_matrix(matrix[self._order][:, self._order])
        self._lu = scipy.sparse.linalg.splu(
            matrix,
            permc_spec="MMD_AT_PLUS_A" if self._order is None else "NATURAL",
            diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )
        self._kernels = kernels
        if kernels is not None:
            lower = scipy.sparse.tril(self._lu.L, -1, format="csr")
            upper = self._lu.U.tocsr()
            strict = scipy.sparse.triu(upper, 1, format="csr")
            perm_r = self._lu.perm_r.astype(np.int64)
            perm_c = self._lu.perm_c.astype(np.int64)
            if self._order is not None:  # A⁻¹ = Qᵀ B⁻¹ Q: fold Q into SuperLU's permutations
                perm_r, perm_c = _composed(self._order, perm_r), _composed(self._order, perm_c)
            self._triangles = (
                lower.indptr.astype(np.int64), lower.indices.astype(np.int64), lower.data,
                strict.indptr.astype(np.int64), strict.indices.astype(np.int64), strict.data,
                1.0 / upper.diagonal(), perm_r, perm_c,
            )  # fmt: skip
            self._work: np.ndarray | None = None

    def _superlu_solve(self, b: np.ndarray) -> np.ndarray:
        if self._order is None:
            return self._lu.solve(b)
        x = np.empty_like(b)
        x[self._order] = self._lu.solve(np.ascontiguousarray(b[self._order]))
        return x

    def solve(self, b: Tensor) -> Tensor:
        """x (n,K) with A x = b for b (n,K) float64 on any device."""
        b_np = np.ascontiguousarray(b.cpu().numpy())
        x = np.empty_like(b_np)
        if self._kernels is None:
            x[...] = self._superlu_solve(b_np)
        else:  # its own scratch: this path runs outside the solver's lock
            self._kernels.lu_solve(*self._triangles, b_np, np.empty_like(b_np), x)
        return torch.from_numpy(x).to(b.device)

    def solve_into(self, b: np.ndarray, x: np.ndarray) -> np.ndarray:
        """A⁻¹ b for C-contiguous float64 NumPy arrays b, x (n,K), written to and returned as x
        (under the solver's lock: the scratch is shared)."""
        if self._kernels is None:
            x[...] = self._superlu_solve(b)
            return x
        if self._work is None or self._work.shape != b.shape:
            self._work = np.empty_like(b)
        self._kernels.lu_solve(*self._triangles, b, self._work, x)
        return x


class _SparseMatrix:
    """A fixed float64 sparse matrix A (n,m), applied to every row of a dense (N,m) tensor.

    On the CPU each row is one SciPy CSR mat-vec on a zero-copy NumPy view, written straight
    into the output (any float dtype): no layout copies, cache-sized working sets. Elsewhere
    it is one torch CSR product.
    """

    def __init__(self, rows: Tensor, cols: Tensor, values: Tensor, shape: tuple[int, int]) -> None:
        self.shape = shape
        if values.device.type == "cpu":
            self._scipy = scipy.sparse.csr_matrix(
                (values.numpy(), (rows.numpy(), cols.numpy())), shape=shape
            )
            self._torch = None
        else:
            self._scipy = None
            coo = torch.sparse_coo_tensor(
                torch.stack([rows, cols]), values, shape, check_invariants=False
            ).coalesce()
            with warnings.catch_warnings():
                # torch flags every CSR construction as beta; CSR is its fast product format.
                warnings.simplefilter("ignore", UserWarning)
                self._torch = coo.to_sparse_csr()

    def apply_rows(self, x: Tensor, dtype: torch.dtype) -> Tensor:
        """(N,n) in ``dtype``: row i is A @ x[i] for x (N,m) of any float dtype."""
        if self._torch is not None:
            return (self._torch @ x.to(torch.float64).T).T.to(dtype).contiguous()
        out = torch.empty(x.shape[0], self.shape[0], dtype=dtype)
        out_np, x_np = out.numpy(), x.detach().numpy()
        for i in range(x.shape[0]):
            out_np[i] = self._scipy @ x_np[i].astype(np.float64, copy=False)
        return out


class _PoissonFunction(torch.autograd.Function):
    """Jacobians (N,F,3,3) → vertices (N,V,3), both in the Jacobians' dtype.

    The map is affine, ``x = S K⁻¹ Z D j + c``, with D = GᵀM acting on each field's 9F
    entries in their own memory order, Z zeroing the pinned rows, K the pinned Laplacian,
    S the per-component centring and c the rest centroids. The N fields are solved as the
    3N float64 columns of one right-hand side. K⁻¹ and Z commute and K is symmetric, so
    the adjoint ``Dᵀ Z K⁻¹ Sᵀ`` reuses the same factor.
    """

    @staticmethod
    def forward(ctx, jac: Tensor, solver: PoissonSolver) -> Tensor:
        ctx.solver = solver
        num = jac.shape[0]
        num_vertices = solver.num_vertices
        if solver._compiled(jac.dtype):
            k, jac_np = solver._kernel_arrays, jac.detach().contiguous().numpy()
            out = _host_empty((num, num_vertices, 3), jac.dtype)
            with solver._lock:
                b, x = solver._scratch(3 * num)
                solver._kernels.divergence(jac_np, k.faces, k.weighted, k.pinned, b)
                x = solver._factor.solve_into(b, x)
                solver._kernels.centred_output(x, k.labels, k.weights, k.centroids, out.numpy())
            return out
        b = solver._divergence.apply_rows(jac.reshape(num, -1), torch.float64)  # (N, 3V)
        b = b.view(num, num_vertices, 3).transpose(0, 1).reshape(num_vertices, 3 * num)
        x = solver._solve_pinned(b)
        x = x - solver._component_mean(x)
        x = x.view(num_vertices, num, 3) + solver._rest_centroids[solver.component_labels][:, None]
        out = torch.empty(num, num_vertices, 3, dtype=jac.dtype, device=jac.device)
        return out.copy_(x.transpose(0, 1))

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor, None]:
        solver = ctx.solver
        num, num_vertices = grad_out.shape[:2]
        if solver._compiled(grad_out.dtype):
            k, grad_np = solver._kernel_arrays, grad_out.contiguous().numpy()
            grad_jac = _host_empty((num, solver.num_faces, 3, 3), grad_out.dtype)
            with solver._lock:
                g, y = solver._scratch(3 * num)
                solver._kernels.centred_adjoint(
                    grad_np, k.labels, k.weights, solver.num_components, k.pinned, g
                )
                y = solver._factor.solve_into(g, y)
                solver._kernels.weighted_gradient(y, k.faces, k.weighted, grad_jac.numpy())
            return grad_jac, None
        g = torch.empty(num_vertices, num, 3, dtype=torch.float64, device=grad_out.device)
        g = g.copy_(grad_out.transpose(0, 1)).view(num_vertices, 3 * num)
        g = g - solver._weights[:, None] * solver._component_sum(g)[solver.component_labels]
        y = solver._solve_pinned(g).view(num_vertices, num, 3).transpose(0, 1).reshape(num, -1)
        grad_jac = solver._weighted_gradient.apply_rows(y, grad_out.dtype)  # (N, 9F)
        return grad_jac.view(num, solver.num_faces, 3, 3), None


class PoissonSolver:
    """Factored Poisson system of one rest mesh; solves many Jacobian fields against it.

    Args:
        vertices: (V,3) float rest positions (any float dtype; the factor's device).
        faces: (F,3) long.
        backend: ``"cholespy"``, ``"scipy"`` or ``"auto"`` (see the module docstring).

    Raises:
        MeshError: malformed vertices or faces (shape, dtype, NaN/Inf, index range).
        ConfigError: an unknown backend, or ``"cholespy"`` asked for but not installed.
    """

    def __init__(self, vertices: Tensor, faces: Tensor, *, backend: Backend = "auto") -> None:
        vertices, faces = _validated(vertices, faces)
        if backend not in ("auto", "cholespy", "scipy"):
            raise ConfigError(f"unknown Poisson backend {backend!r}; use auto, cholespy or scipy")
        self.device = vertices.device
        self.faces = faces
        self.vertices = vertices.detach().clone()
        rest = vertices.detach().to(torch.float64)
        num_vertices = rest.shape[0]

        grads = operators.hat_gradients(rest, faces)  # (F,3,3): ∇φ per corner
        areas = operators.face_areas(rest, faces)
        self._hat_gradients = grads

        # Components through non-degenerate faces only: degenerate faces carry no stiffness,
        # so a vertex held by nothing else must be pinned on its own.
        live = (grads != 0).flatten(1).any(1)
        self.component_labels = operators.connected_components(faces[live], num_vertices)
        self.num_components = int(self.component_labels.max()) + 1
        labels = self.component_labels
        orphans = int(
            torch.isin(torch.arange(num_vertices, device=faces.device), faces[live])
            .logical_not()
            .sum()
        )
        if orphans:
            warnings.warn(
                f"{orphans} vertices belong to no non-degenerate face; they keep their rest positions",
                stacklevel=2,
            )

        # Centroid weights: barycentric areas normalized per component (uniform where a
        # component has no area, e.g. an isolated vertex).
        vertex_area = operators.vertex_areas(rest, faces)
        comp_area = torch.zeros(self.num_components, dtype=torch.float64, device=self.device)
        comp_area.index_add_(0, labels, vertex_area)
        comp_count = torch.bincount(labels, minlength=self.num_components).to(torch.float64)
        has_area = comp_area > 0
        self._weights = torch.where(
            has_area[labels],
            vertex_area / torch.where(has_area, comp_area, 1.0)[labels],
            1.0 / comp_count[labels],
        )
        self._rest_centroids = self._component_sum(self._weights[:, None] * rest)  # (C,3)

        # Pin the lowest-index vertex of each component.
        first = torch.full(
            (self.num_components,), num_vertices, dtype=torch.long, device=self.device
        )
        self._pinned = first.scatter_reduce(
            0, labels, torch.arange(num_vertices, device=self.device), "amin"
        )
        pinned_mask = torch.zeros(num_vertices, dtype=torch.bool, device=self.device)
        pinned_mask[self._pinned] = True

        rows, cols, values = operators.stiffness_entries(rest, faces)
        keep = ~(pinned_mask[rows] | pinned_mask[cols])
        rows = torch.cat([rows[keep], self._pinned])
        cols = torch.cat([cols[keep], self._pinned])
        values = torch.cat(
            [values[keep], torch.ones(self.num_components, dtype=torch.float64, device=self.device)]
        )
        matrix = torch.sparse_coo_tensor(
            torch.stack([rows, cols]), values, (num_vertices, num_vertices), check_invariants=False
        ).coalesce()
        self._kernels = _cpu_kernels() if self.device.type == "cpu" else None
        self._factor, self.backend = _factorize(matrix, backend, self._kernels)

        # D = GᵀM as a (3V, 9F) matrix between the memory orders of vertices (v, c) and of
        # Jacobians (f, c, k), and its transpose MG; both stored so neither pass transposes.
        gradient = operators.gradient_operator(rest, faces)
        grad_row, vertex = gradient.indices()
        face, k = grad_row // 3, grad_row % 3
        weighted = gradient.values() * areas[face]
        vert_idx = torch.cat([3 * vertex + c for c in range(3)])
        jac_idx = torch.cat([9 * face + 3 * c + k for c in range(3)])
        weighted = weighted.repeat(3)
        self._divergence = _SparseMatrix(
            vert_idx, jac_idx, weighted, (3 * num_vertices, 9 * len(faces))
        )
        self._weighted_gradient = _SparseMatrix(
            jac_idx, vert_idx, weighted, (9 * len(faces), 3 * num_vertices)
        )

        # CPU tensors with numba: compiled kernels for the fixed products and the centring,
        # between the callers' tensors and two reused float64 buffers.
        self._lock = threading.Lock()
        self._buffers: tuple[np.ndarray, np.ndarray] | None = None
        if self._kernels is not None:
            self._kernel_arrays = _KernelArrays(
                faces=faces.numpy(),
                weighted=(areas[:, None, None] * grads).numpy(),
                pinned=self._pinned.numpy(),
                labels=labels.numpy(),
                weights=self._weights.numpy(),
                centroids=self._rest_centroids.numpy(),
            )

    @property
    def num_vertices(self) -> int:
        return self.vertices.shape[0]

    @property
    def num_faces(self) -> int:
        return self.faces.shape[0]

    def jacobians(self, vertices: Tensor) -> Tensor:
        """Per-face Jacobians (..., F, 3, 3) of the vertex map rest → ``vertices`` (..., V, 3).

        ``J[..., f, c, k] = ∂Φ_c/∂x_k`` on face f (tangent part only); differentiable;
        returned in the dtype of ``vertices``.
        """
        if vertices.shape[-2:] != (self.num_vertices, 3):
            raise MeshError(
                f"vertices must have shape (..., {self.num_vertices}, 3), got {tuple(vertices.shape)}"
            )
        self._check_device(vertices)
        corners = vertices.to(torch.float64)[..., self.faces, :]  # (..., F, corner, c)
        jac = torch.einsum("...fic,fik->...fck", corners, self._hat_gradients)
        return jac.to(vertices.dtype)

    def solve(self, jacobians: Tensor) -> Tensor:
        """Vertices (..., V, 3) whose per-face gradients best match ``jacobians`` (..., F, 3, 3).

        Leading dimensions (frames) are solved together as extra right-hand sides of one
        factored system. Differentiable (first order) w.r.t. ``jacobians``; the backward
        pass is one more solve with the same factor. Returns the Jacobians' dtype.
        """
        if jacobians.shape[-3:] != (self.num_faces, 3, 3):
            raise MeshError(
                f"Jacobians must have shape (..., {self.num_faces}, 3, 3), got {tuple(jacobians.shape)}"
            )
        if not jacobians.is_floating_point():
            raise MeshError(f"Jacobians must be floating point, got {jacobians.dtype}")
        self._check_device(jacobians)
        batch = jacobians.shape[:-3]
        out = _PoissonFunction.apply(jacobians.reshape(-1, self.num_faces, 3, 3), self)
        return out.reshape(*batch, self.num_vertices, 3)

    # internals -------------------------------------------------------------------------

    def _check_device(self, x: Tensor) -> None:
        if x.device != self.device:
            raise MeshError(
                f"input is on {x.device} but the Poisson solver was built on {self.device}"
            )

    def _compiled(self, dtype: torch.dtype) -> bool:
        """Whether the compiled CPU kernels take tensors of ``dtype`` (float32 and float64)."""
        return self._kernels is not None and dtype in (torch.float32, torch.float64)

    def _scratch(self, cols: int) -> tuple[np.ndarray, np.ndarray]:
        """Two float64 (V, cols) buffers, kept for the next call with as many columns."""
        if self._buffers is None or self._buffers[0].shape[1] != cols:
            self._buffers = (
                np.empty((self.num_vertices, cols)),
                np.empty((self.num_vertices, cols)),
            )
        return self._buffers

    def _solve_pinned(self, b: Tensor) -> Tensor:
        """K⁻¹ Z b for b (V,K) float64: pinned rows of b are zeroed, so they solve to 0."""
        return self._factor.solve(b.index_fill(0, self._pinned, 0.0))

    def _component_sum(self, x: Tensor) -> Tensor:
        """Per-component sums (C,K) of the rows of x (V,K)."""
        out = torch.zeros(self.num_components, x.shape[1], dtype=x.dtype, device=x.device)
        return out.index_add_(0, self.component_labels, x)

    def _component_mean(self, x: Tensor) -> Tensor:
        """Area-weighted component centroid of x (V,K), broadcast back to (V,K)."""
        return self._component_sum(self._weights[:, None] * x)[self.component_labels]


@dataclass(frozen=True)
class _KernelArrays:
    """The rest mesh's arrays that the CPU kernels read (NumPy views of the solver's tensors)."""

    faces: np.ndarray
    """(F,3) int64 corner indices."""
    weighted: np.ndarray
    """(F,3,3) float64: face area times the gradient of corner i's hat function, [f, i, k]."""
    pinned: np.ndarray
    """(C,) int64: the pinned vertex of each component."""
    labels: np.ndarray
    """(V,) int64 component of each vertex."""
    weights: np.ndarray
    """(V,) float64 centroid weights, summing to 1 per component."""
    centroids: np.ndarray
    """(C,3) float64 rest centroids."""


def _host_empty(shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    """An uninitialized CPU tensor in NumPy's memory: NumPy asks Linux for 2 MiB pages for
    large arrays (madvise), so first writing a 40 MB gradient costs about 5 ms instead of
    the 25 ms of its 4 KiB page faults in torch's own allocation."""
    return torch.from_numpy(np.empty(shape, dtype=torch.empty(0, dtype=dtype).numpy().dtype))


def _cpu_kernels():
    """The module of compiled CPU kernels, or None when numba does not import."""
    try:
        return importlib.import_module("textmesh4d.geometry.poisson_kernels")
    except ImportError:
        return None


def _validated(vertices, faces) -> tuple[Tensor, Tensor]:
    vertices = torch.as_tensor(vertices)
    faces = torch.as_tensor(faces, device=vertices.device)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not vertices.is_floating_point():
        raise MeshError(
            f"vertices must be a (V,3) float tensor, got {tuple(vertices.shape)} {vertices.dtype}"
        )
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.is_floating_point() or faces.shape[0] == 0:
        raise MeshError(
            f"faces must be a non-empty (F,3) integer tensor, got {tuple(faces.shape)} {faces.dtype}"
        )
    if not torch.isfinite(vertices).all():
        raise MeshError("vertices contain NaN or Inf")
    faces = faces.long()
    if faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise MeshError(
            f"face indices must lie in [0, {vertices.shape[0]}), got [{int(faces.min())}, {int(faces.max())}]"
        )
    return vertices, faces


def _factorize(matrix: Tensor, backend: Backend, kernels=None):
    """Factor the SPD ``matrix`` (coalesced COO) with the requested backend → (factor, name).

    ``auto`` on the CPU with the compiled ``kernels`` is SuperLU's factor solved by them
    (faster than cholespy's CPU solve, whose wheels carry the reference BLAS); elsewhere
    cholespy when it imports."""
    n = matrix.shape[0]
    rows, cols = matrix.indices()
    values = matrix.values()
    if backend == "auto" and kernels is not None:
        return _ScipyFactor(n, rows, cols, values, kernels), "scipy"
    if backend in ("auto", "cholespy"):
        try:
            import cholespy  # noqa: F401
        except ImportError:
            if backend == "cholespy":
                raise ConfigError(
                    "Poisson backend 'cholespy' needs the cholespy package: pip install cholespy"
                ) from None
        else:
            try:
                return _CholespyFactor(n, rows, cols, values), "cholespy"
            except (ValueError, RuntimeError) as err:
                if backend == "cholespy":
                    raise MeshError(
                        f"cholespy could not factor the Poisson system: {err}"
                    ) from None
                warnings.warn(f"cholespy failed ({err}); using the scipy backend", stacklevel=3)
    return _ScipyFactor(n, rows, cols, values, kernels), "scipy"
