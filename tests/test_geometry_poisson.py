"""Known answers for the Poisson solver: round trips, constant linear maps, the normal
equations, gradcheck, batching, multi-part, open and degenerate meshes, both backends."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import pytest
import scipy.sparse
import torch

import textmesh4d
from textmesh4d.errors import ConfigError, MeshError
from textmesh4d.geometry import PoissonSolver, load_mesh
from textmesh4d.geometry import operators as op
from textmesh4d.geometry import primitives as prim

BACKENDS = ["cholespy", "scipy"]


def _two_spheres():
    a, f = prim.icosphere(2, radius=1.0)
    b = a * 0.5 + torch.tensor([3.0, 0.5, 0.0])
    return torch.cat([a, b]), torch.cat([f, f + len(a)])


def _jittered():
    v, f = prim.icosphere(2)
    g = torch.Generator().manual_seed(1)
    return v + 0.04 * torch.randn(v.shape, generator=g), f


MESHES = {
    "icosphere": lambda: prim.icosphere(3),
    "grid": lambda: prim.grid(12, 9, 2.0, 1.5),
    "open_tube": lambda: prim.tube(16, 8, capped=False),
    "torus": lambda: prim.torus(24, 12),
    "two_spheres": _two_spheres,
    "jittered": _jittered,
}


def _diag(v):
    return (v.amax(0) - v.amin(0)).norm().item()


def _identity(num_faces, dtype=torch.float32, batch=()):
    return torch.eye(3, dtype=dtype).expand(*batch, num_faces, 3, 3)


def _area_centroids(v_rest, f, x):
    """Per-vertex (V,3) area-weighted centroid of x over each component of the rest mesh."""
    labels = op.connected_components(f, len(v_rest))
    a = op.vertex_areas(v_rest.double(), f)
    num = labels.max().item() + 1
    total = torch.zeros(num, dtype=torch.float64).index_add_(0, labels, a)
    sums = torch.zeros(num, 3, dtype=torch.float64).index_add_(0, labels, a[:, None] * x.double())
    return (sums / total[:, None])[labels]


def _bend(v):
    """A smooth non-rigid map: bend, twist and stretch."""
    x, y, z = v.unbind(-1)
    return torch.stack([1.3 * x + 0.2 * torch.sin(2 * y), y + 0.3 * x**2, z * (1 + 0.2 * y)], -1)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", sorted(MESHES))
def test_identity_jacobians_give_back_the_rest_mesh(name, backend):
    v, f = MESHES[name]()
    solver = PoissonSolver(v, f, backend=backend)
    assert solver.backend == backend
    out = solver.solve(_identity(len(f)))
    assert out.dtype == torch.float32 and out.shape == v.shape
    assert (out - v).abs().max().item() <= 1e-6 * _diag(v)
    # jacobians(V) of the rest mesh is the tangent projector; it round-trips as well
    assert (solver.solve(solver.jacobians(v)) - v).abs().max().item() <= 1e-6 * _diag(v)


def test_round_trips_on_the_bundled_uv_mesh_whole_open_and_in_two_parts():
    mesh = load_mesh(Path(textmesh4d.__file__).parent / "assets" / "cube.obj")
    v, f = mesh.vertices, mesh.faces  # welded across its UV seams
    top = v[f].mean(1)[:, 1] > 0.499
    variants = {
        "closed": (v, f),
        "open": (v, f[~top]),  # the top side removed: one boundary loop, unused vertices
        "two_parts": (torch.cat([v, v * 0.3 + 2.0]), torch.cat([f, f + len(v)])),
    }
    for name, (verts, faces) in variants.items():
        with warnings.catch_warnings():
            warnings.simplefilter(
                "ignore"
            )  # the open variant leaves the top's inner vertices unused
            solver = PoissonSolver(verts, faces)
        tol = 1e-6 * _diag(verts)
        assert (solver.solve(_identity(len(faces))) - verts).abs().max().item() <= tol, name
        assert (solver.solve(solver.jacobians(verts)) - verts).abs().max().item() <= tol, name


def test_jacobian_layout_maps_rest_edges_to_deformed_edges():
    v, f = _jittered()
    v = v.double()
    solver = PoissonSolver(v, f)
    target = _bend(v)
    jac = solver.jacobians(target)  # (F,3,3)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        rest_edge = v[f[:, b]] - v[f[:, a]]
        torch.testing.assert_close(
            (jac @ rest_edge[:, :, None])[..., 0],
            target[f[:, b]] - target[f[:, a]],
            rtol=0,
            atol=1e-12,
        )
    n = op.face_normals(v, f)
    proj = torch.eye(3, dtype=v.dtype) - n[:, :, None] * n[:, None, :]
    torch.testing.assert_close(solver.jacobians(v), proj, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["icosphere", "open_tube", "two_spheres", "jittered"])
def test_jacobians_of_a_deformation_round_trip_up_to_centroid(name):
    v, f = MESHES[name]()
    v = v.double()
    target = _bend(v)
    out = PoissonSolver(v, f).solve(PoissonSolver(v, f).jacobians(target))
    expected = target - _area_centroids(v, f, target) + _area_centroids(v, f, v)
    assert (out - expected).abs().max().item() <= 1e-9 * _diag(v)


@pytest.mark.parametrize("name", ["icosphere", "grid", "two_spheres"])
def test_constant_rotation_and_scale_act_about_each_component_centroid(name):
    v, f = MESHES[name]()
    v = v.double()
    solver = PoissonSolver(v, f)
    angle = torch.tensor(0.7, dtype=torch.float64)
    c, s = torch.cos(angle), torch.sin(angle)
    rot = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float64)
    rot = rot @ torch.linalg.matrix_exp(
        torch.tensor([[0, -0.3, 0], [0.3, 0, 0], [0, 0, 0.0]]).double()
    )
    centre = _area_centroids(v, f, v)
    for linear in (rot, 1.7 * torch.eye(3, dtype=torch.float64)):
        out = solver.solve(linear.expand(len(f), 3, 3))
        expected = centre + (v - centre) @ linear.T
        assert (out - expected).abs().max().item() <= 1e-9 * _diag(v)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", ["jittered", "two_spheres", "grid"])
def test_random_jacobians_satisfy_the_normal_equations(name, backend):
    v, f = MESHES[name]()
    v = v.double()
    jac = torch.randn(len(f), 3, 3, dtype=torch.float64)
    out = PoissonSolver(v, f, backend=backend).solve(jac)
    g = op.gradient_operator(v, f)
    m = op.face_areas(v, f).repeat_interleave(3)
    rhs = g.t() @ (m[:, None] * jac.transpose(1, 2).reshape(-1, 3))  # Gᵀ M J
    lhs = op.cotangent_laplacian(v, f) @ out
    assert (lhs - rhs).abs().max().item() <= 1e-10 * rhs.abs().max().item()
    # the translation left free by the equations is fixed by the rest centroid
    torch.testing.assert_close(
        _area_centroids(v, f, out), _area_centroids(v, f, v), rtol=0, atol=1e-12
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_float64(backend):
    v, f = prim.icosphere(0)  # 20 faces, 2 fields: a 360-column Jacobian
    solver = PoissonSolver(v.double(), f, backend=backend)
    jac = torch.randn(2, len(f), 3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(solver.solve, (jac,), eps=1e-6, atol=1e-8)


def test_gradcheck_float64_multi_part_open_mesh():
    a, fa = prim.grid(3, 2)
    b, fb = prim.tube(5, 2, capped=False)
    v = torch.cat([a, b + 3.0]).double()
    f = torch.cat([fa, fb + len(a)])
    solver = PoissonSolver(v, f)
    assert solver.num_components == 2
    jac = torch.randn(len(f), 3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(solver.solve, (jac,), eps=1e-6, atol=1e-8)


def test_batched_equals_looped_and_dtype_follows_input():
    v, f = _jittered()
    solver = PoissonSolver(v, f)
    jac = torch.eye(3) + 0.3 * torch.randn(2, 3, len(f), 3, 3)
    batched = solver.solve(jac)
    assert batched.shape == (2, 3, len(v), 3) and batched.dtype == torch.float32
    looped = torch.stack([torch.stack([solver.solve(j) for j in row]) for row in jac])
    torch.testing.assert_close(batched, looped, rtol=0, atol=1e-6)
    assert solver.solve(jac.double()).dtype == torch.float64
    # gradients of a batched loss equal those of the looped one
    j1 = jac.clone().requires_grad_()
    j2 = jac.clone().requires_grad_()
    weights = torch.randn(2, 3, len(v), 3)
    (solver.solve(j1) * weights).sum().backward()
    sum(
        (solver.solve(j2[i, k]) * weights[i, k]).sum() for i in range(2) for k in range(3)
    ).backward()
    torch.testing.assert_close(j1.grad, j2.grad, rtol=1e-5, atol=1e-6)


def test_backends_agree():
    v, f = _two_spheres()
    jac = torch.randn(4, len(f), 3, 3, dtype=torch.float64)
    a = PoissonSolver(v, f, backend="cholespy").solve(jac)
    b = PoissonSolver(v, f, backend="scipy").solve(jac)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-9)


@pytest.mark.parametrize("compiled", [True, False])
def test_nested_dissection_ordering_gives_the_same_solve_with_less_fill(monkeypatch, compiled):
    """The SuperLU factor ordered by METIS's nested dissection (pymetis) and by SuperLU's
    own minimum degree solve the same pinned system, forward and backward, on a two-part
    mesh, with the compiled triangular solves and with SuperLU's; on a finer sphere the
    dissection leaves fewer entries in L and U (146,562 against 179,960 at icosphere(4))."""
    from textmesh4d.geometry.poisson import nested_dissection

    if not compiled:
        monkeypatch.setitem(sys.modules, "textmesh4d.geometry.poisson_kernels", None)
    v, f = _two_spheres()
    g = torch.Generator().manual_seed(5)
    jac = torch.randn(3, len(f), 3, 3, dtype=torch.float64, generator=g)
    grad = torch.randn(3, len(v), 3, dtype=torch.float64, generator=g)
    results, fills = [], []
    for metis in (True, False):
        if not metis:  # makes `import pymetis` fail
            monkeypatch.setitem(sys.modules, "pymetis", None)
        solver = PoissonSolver(v, f, backend="scipy")
        factor = solver._factor
        assert (factor._order is not None) == metis
        j = jac.clone().requires_grad_()
        out = solver.solve(j)
        out.backward(grad)
        results.append((out.detach(), j.grad))
        sphere = PoissonSolver(*prim.icosphere(4), backend="scipy")._factor._lu
        fills.append(sphere.L.nnz + sphere.U.nnz)
    (out_a, grad_a), (out_b, grad_b) = results
    torch.testing.assert_close(out_a, out_b, rtol=0, atol=1e-10)
    torch.testing.assert_close(grad_a, grad_b, rtol=0, atol=1e-10)
    assert fills[0] < 0.9 * fills[1], fills
    monkeypatch.undo()
    laplacian = op.cotangent_laplacian(v.double(), f).to_dense().numpy()
    order = nested_dissection(scipy.sparse.csr_matrix(laplacian))
    assert order is not None and sorted(order.tolist()) == list(range(len(v)))


def test_auto_falls_back_to_scipy_without_cholespy(monkeypatch):
    v, f = prim.icosphere(1)
    # on the CPU with the compiled kernels auto is SuperLU's factor with compiled solves
    assert PoissonSolver(v, f).backend == "scipy"
    monkeypatch.setitem(sys.modules, "textmesh4d.geometry.poisson_kernels", None)
    assert PoissonSolver(v, f).backend == "cholespy"
    monkeypatch.setitem(sys.modules, "cholespy", None)  # makes `import cholespy` fail
    solver = PoissonSolver(v, f)
    assert solver.backend == "scipy"
    assert (solver.solve(_identity(len(f))) - v).abs().max() < 1e-6
    with pytest.raises(ConfigError, match="cholespy"):
        PoissonSolver(v, f, backend="cholespy")


@pytest.mark.parametrize("backend", BACKENDS)
def test_compiled_cpu_kernels_equal_the_sparse_products_forward_and_backward(monkeypatch, backend):
    v, f = _two_spheres()
    g = torch.Generator().manual_seed(3)
    jac = torch.randn(3, len(f), 3, 3, dtype=torch.float64, generator=g)
    grad = torch.randn(3, len(v), 3, dtype=torch.float64, generator=g)
    results = []
    for compiled in (True, False):
        if not compiled:  # without numba: the SciPy sparse products
            monkeypatch.setitem(sys.modules, "textmesh4d.geometry.poisson_kernels", None)
        solver = PoissonSolver(v, f, backend=backend)
        assert (solver._kernels is not None) == compiled
        j = jac.clone().requires_grad_()
        out = solver.solve(j)
        out.backward(grad)
        results.append((out.detach(), j.grad))
    (out_a, grad_a), (out_b, grad_b) = results
    torch.testing.assert_close(out_a, out_b, rtol=0, atol=1e-12)
    torch.testing.assert_close(grad_a, grad_b, rtol=0, atol=1e-12)


def test_half_precision_jacobians_take_the_sparse_products():
    v, f = prim.icosphere(2)
    solver = PoissonSolver(v, f)
    out = solver.solve(_identity(len(f), dtype=torch.float16))
    assert out.dtype == torch.float16
    assert (out.float() - v).abs().max() < 2e-2


def test_isolated_vertex_keeps_its_rest_position():
    v, f = prim.icosphere(2)
    v = torch.cat([v, torch.tensor([[5.0, 5.0, 5.0]])])
    with pytest.warns(UserWarning, match="1 vertices belong to no"):
        solver = PoissonSolver(v, f)
    assert solver.num_components == 2
    out = solver.solve(2.0 * _identity(len(f)))
    torch.testing.assert_close(out[-1], v[-1])
    centre = _area_centroids(v[:-1], f, v[:-1]).float()
    torch.testing.assert_close(out[:-1], centre + 2.0 * (v[:-1] - centre), rtol=0, atol=1e-5)


def test_degenerate_faces_do_not_break_the_factorization():
    v, f = prim.grid(4, 4)
    # A vertex on an edge's midpoint with a zero-area sliver, and a face with a repeated index.
    mid = (v[f[0, 0]] + v[f[0, 1]]) / 2
    v = torch.cat([v, mid[None]])
    f = torch.cat([f, torch.tensor([[f[0, 0], len(v) - 1, f[0, 1]], [1, 1, 2]])])
    with pytest.warns(UserWarning, match="1 vertices"):
        solver = PoissonSolver(v, f)
    out = solver.solve(_identity(len(f)))
    assert torch.isfinite(out).all()
    assert (out - v).abs().max() < 1e-6


def test_bad_inputs_raise_our_errors():
    v, f = prim.icosphere(1)
    with pytest.raises(MeshError):
        PoissonSolver(v, f + 1000)
    with pytest.raises(MeshError):
        PoissonSolver(torch.full_like(v, float("nan")), f)
    with pytest.raises(MeshError):
        PoissonSolver(v[:, :2], f)
    with pytest.raises(ConfigError):
        PoissonSolver(v, f, backend="cusparse")  # type: ignore[arg-type]
    solver = PoissonSolver(v, f)
    with pytest.raises(MeshError, match="shape"):
        solver.solve(torch.zeros(len(f) + 1, 3, 3))
    with pytest.raises(MeshError, match="shape"):
        solver.jacobians(v[:-1])


def test_float32_inputs_keep_1e6_of_the_diagonal_on_a_larger_mesh():
    v, f = prim.icosphere(5)  # 10242 vertices
    solver = PoissonSolver(v, f)
    target = _bend(v)
    out = solver.solve(solver.jacobians(target))
    expected = (target.double() - _area_centroids(v, f, target) + _area_centroids(v, f, v)).float()
    assert (out - expected).abs().max().item() <= 1e-6 * _diag(target)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_solve_matches_cpu_with_more_than_128_right_hand_sides():
    v, f = _two_spheres()
    jac = torch.eye(3) + 0.2 * torch.randn(50, len(f), 3, 3)  # 150 columns: chunked on CUDA
    cpu = PoissonSolver(v, f)
    gpu = PoissonSolver(v.cuda(), f.cuda())
    assert gpu.backend == "cholespy"
    j_cpu = jac.clone().requires_grad_()
    j_gpu = jac.cuda().requires_grad_()
    out_cpu, out_gpu = cpu.solve(j_cpu), gpu.solve(j_gpu)
    assert out_gpu.device.type == "cuda"
    torch.testing.assert_close(out_gpu.cpu(), out_cpu, rtol=0, atol=1e-5)
    out_cpu.square().sum().backward()
    out_gpu.square().sum().backward()
    torch.testing.assert_close(j_gpu.grad.cpu(), j_cpu.grad, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(gpu.solve(_identity(len(f)).cuda()).cpu(), v, rtol=0, atol=1e-5)
