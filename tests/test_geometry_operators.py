"""Known answers for the mesh operators: libigl's cotmatrix, exact gradients of linear
functions, tangent projectors, closed-form areas, angles and component counts."""

from __future__ import annotations

import math

import igl
import numpy as np
import pytest
import torch

from textmesh4d.errors import MeshError
from textmesh4d.geometry import operators as op
from textmesh4d.geometry import primitives as prim


def _jittered(seed: int = 0):
    """An icosphere with every vertex moved randomly: irregular, obtuse triangles."""
    v, f = prim.icosphere(2)
    g = torch.Generator().manual_seed(seed)
    return (v.double() + 0.05 * torch.randn(v.shape, generator=g, dtype=torch.float64)), f


MESHES = {
    "icosphere": lambda: prim.icosphere(2),
    "grid": lambda: prim.grid(6, 5, 2.0, 1.5),
    "torus": lambda: prim.torus(12, 8),
    "jittered": _jittered,
    "open_tube": lambda: prim.tube(10, 6, capped=False),
}


def _mesh(name: str):
    v, f = MESHES[name]()
    return v.double(), f


def _tangent_projectors(v, f):
    n = op.face_normals(v, f)
    return torch.eye(3, dtype=v.dtype) - n[:, :, None] * n[:, None, :]


@pytest.mark.parametrize("name", sorted(MESHES))
def test_laplacian_equals_minus_libigl_cotmatrix(name):
    v, f = _mesh(name)
    ours = op.cotangent_laplacian(v, f).to_dense().numpy()
    ref = igl.cotmatrix(v.numpy(), f.numpy()).toarray()
    np.testing.assert_allclose(ours, -ref, rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", ["jittered", "open_tube"])
def test_laplacian_is_gt_m_g_and_psd_with_constant_kernel(name):
    v, f = _mesh(name)
    g = op.gradient_operator(v, f).to_dense()
    m = op.face_areas(v, f).repeat_interleave(3)
    lap = op.cotangent_laplacian(v, f).to_dense()
    torch.testing.assert_close(lap, g.T @ (m[:, None] * g), rtol=0, atol=1e-12)
    torch.testing.assert_close(
        lap.sum(1), torch.zeros(v.shape[0], dtype=v.dtype), rtol=0, atol=1e-12
    )
    eig = torch.linalg.eigvalsh(lap)
    assert eig[0] > -1e-12 and eig[1] > 1e-6  # PSD, one zero eigenvalue (connected mesh)


@pytest.mark.parametrize("name", sorted(MESHES))
def test_gradient_of_linear_function_is_its_tangent_part(name):
    v, f = _mesh(name)
    a = torch.tensor([0.3, -1.2, 0.7], dtype=v.dtype)
    u = v @ a + 2.5
    grad = (op.gradient_operator(v, f) @ u[:, None]).reshape(-1, 3)
    torch.testing.assert_close(grad, _tangent_projectors(v, f) @ a, rtol=0, atol=1e-10)


def test_gradient_is_exact_on_a_plane():
    v, f = _mesh("grid")  # the XY plane: the gradient of a·x + b is (a_x, a_y, 0) on every face
    a = torch.tensor([0.3, -1.2, 0.7], dtype=v.dtype)
    grad = (op.gradient_operator(v, f) @ (v @ a + 4.0)[:, None]).reshape(-1, 3)
    torch.testing.assert_close(
        grad, a.new_tensor([0.3, -1.2, 0.0]).expand_as(grad), rtol=0, atol=1e-12
    )


@pytest.mark.parametrize("name", sorted(MESHES))
def test_gradient_of_positions_is_the_tangent_projector(name):
    v, f = _mesh(name)
    blocks = (op.gradient_operator(v, f) @ v).reshape(-1, 3, 3)
    torch.testing.assert_close(blocks, _tangent_projectors(v, f), rtol=0, atol=1e-10)


def test_scipy_gradient_operator_matches_torch():
    v, f = _mesh("jittered")
    dense = op.gradient_operator(v, f).to_dense().numpy()
    np.testing.assert_array_equal(op.gradient_operator_scipy(v, f).toarray(), dense)


def test_areas_of_a_box_and_vertex_areas_sum():
    v, f = prim.box((1.0, 2.0, 3.0), segments=3)
    v = v.double()
    total = 2 * (1 * 2 + 2 * 3 + 3 * 1)
    assert op.face_areas(v, f).sum().item() == pytest.approx(total, abs=1e-12)
    assert op.vertex_areas(v, f).sum().item() == pytest.approx(total, abs=1e-12)
    tri = torch.tensor([[0.0, 0, 0], [3, 0, 0], [0, 4, 0]], dtype=torch.float64)
    assert op.face_areas(tri, torch.tensor([[0, 1, 2]])).item() == 6.0
    torch.testing.assert_close(
        op.vertex_areas(tri, torch.tensor([[0, 1, 2]])), torch.full((3,), 2.0, dtype=torch.float64)
    )


def test_face_normals_of_a_box_point_outwards():
    v, f = prim.box(segments=2)
    n = op.face_normals(v.double(), f)
    centers = v.double()[f].mean(1)
    axis = centers.abs().argmax(1)
    expected = torch.zeros_like(n)
    expected[torch.arange(len(n)), axis] = centers[torch.arange(len(n)), axis].sign()
    torch.testing.assert_close(n, expected, rtol=0, atol=1e-12)


def test_vertex_normals_of_a_plane_and_a_sphere():
    v, f = _mesh("grid")
    torch.testing.assert_close(
        op.vertex_normals(v, f), v.new_tensor([0, 0, 1.0]).expand_as(v), rtol=0, atol=1e-12
    )
    v, f = _mesh("icosphere")  # a symmetric tessellation of the unit sphere: normals are radial
    cos = (op.vertex_normals(v, f) * v).sum(1)
    assert cos.min() > 0.999
    torch.testing.assert_close(
        op.vertex_normals(v, f).norm(dim=1), torch.ones(len(v), dtype=v.dtype)
    )


def test_corner_cotangents_known_triangles_and_angle_sum():
    right = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.float64)
    cot = op.corner_cotangents(right, torch.tensor([[0, 1, 2]]))
    torch.testing.assert_close(cot, torch.tensor([[0.0, 1.0, 1.0]], dtype=torch.float64))
    equi = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0.5, math.sqrt(3) / 2, 0]], dtype=torch.float64)
    cot = op.corner_cotangents(equi, torch.tensor([[0, 1, 2]]))
    torch.testing.assert_close(cot, torch.full((1, 3), 1 / math.sqrt(3), dtype=torch.float64))
    v, f = _mesh("jittered")
    angles = torch.atan2(torch.ones(()), op.corner_cotangents(v, f).float())  # acot in (0, π)
    torch.testing.assert_close(angles.sum(1), torch.full((len(f),), math.pi), rtol=0, atol=1e-5)


def test_degenerate_faces_give_zeros_not_nan():
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2], [0, 1, 3]])  # face 0 is collinear
    for out in (
        op.face_normals(v, f),
        op.corner_cotangents(v, f),
        op.hat_gradients(v, f),
        op.cotangent_laplacian(v, f).to_dense(),
    ):
        assert torch.isfinite(out).all()
    assert (op.face_normals(v, f)[0] == 0).all()
    assert (op.corner_cotangents(v, f)[0] == 0).all()
    assert (op.hat_gradients(v, f)[0] == 0).all()
    torch.testing.assert_close(op.face_normals(v, f)[1], v.new_tensor([0, 0, 1.0]))
    torch.testing.assert_close(op.face_frames(v, f)[0], torch.eye(3, dtype=v.dtype))


def test_unique_edges_euler_and_order():
    v, f = _mesh("icosphere")
    e = op.unique_edges(f)
    assert e.dtype == torch.long and e.shape == (3 * len(f) // 2, 2)
    assert len(v) - len(e) + len(f) == 2  # Euler characteristic of a sphere
    assert (e[:, 0] < e[:, 1]).all()
    key = e[:, 0] * len(v) + e[:, 1]
    assert (key[1:] > key[:-1]).all()
    torch.testing.assert_close(op.unique_edges(f[torch.randperm(len(f))]), e)


@pytest.mark.parametrize("name", ["jittered", "open_tube"])
def test_edge_cotangent_weights_are_minus_the_laplacian_off_diagonal(name):
    v, f = _mesh(name)
    edges, w = op.edge_cotangent_weights(v, f)
    ref = igl.cotmatrix(v.numpy(), f.numpy()).toarray()
    np.testing.assert_allclose(w.numpy(), ref[edges[:, 0].numpy(), edges[:, 1].numpy()], atol=1e-12)
    # a boundary edge gets a single cotangent: the right triangle's hypotenuse weighs cot(90°)/2 = 0
    tri = torch.tensor([[0.0, 0, 0], [2, 0, 0], [0, 2, 0]], dtype=torch.float64)
    edges, w = op.edge_cotangent_weights(tri, torch.tensor([[0, 1, 2]]))
    assert edges.tolist() == [[0, 1], [0, 2], [1, 2]]
    torch.testing.assert_close(w, w.new_tensor([0.5, 0.5, 0.0]))


def test_face_frames_are_right_handed_orthonormal():
    v, f = _mesh("jittered")
    frames = op.face_frames(v, f)
    eye = torch.eye(3, dtype=v.dtype).expand_as(frames)
    torch.testing.assert_close(frames.transpose(1, 2) @ frames, eye, rtol=0, atol=1e-12)
    torch.testing.assert_close(torch.linalg.det(frames), torch.ones(len(f), dtype=v.dtype))
    torch.testing.assert_close(frames[..., 2], op.face_normals(v, f))
    edge = v[f[:, 1]] - v[f[:, 0]]
    torch.testing.assert_close(frames[..., 0], edge / edge.norm(dim=1, keepdim=True))


def test_connected_components_of_two_spheres_and_an_isolated_vertex():
    v, f = prim.icosphere(1)
    n = len(v)
    faces = torch.cat([f + n, f])  # second sphere listed first: labels still follow vertex order
    labels = op.connected_components(faces, 2 * n + 1)
    assert labels.dtype == torch.long
    assert labels.tolist() == [0] * n + [1] * n + [2]
    with pytest.raises(MeshError):
        op.connected_components(faces, n)


def test_dtype_is_preserved():
    v, f = prim.icosphere(1)
    assert op.cotangent_laplacian(v, f).dtype == torch.float32
    assert op.hat_gradients(v, f).dtype == torch.float32
    assert op.face_frames(v, f).dtype == torch.float32
