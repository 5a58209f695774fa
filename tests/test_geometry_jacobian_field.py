"""Known answers for the Jacobian deformation field: identity at initialization, exact
rigid motions, constant Jacobian offsets, one batched solve, gradients by gradcheck."""

from __future__ import annotations

import math

import pytest
import torch

from textmesh4d.errors import ConfigError, MeshError
from textmesh4d.geometry import JacobianDeformationField, PoissonSolver
from textmesh4d.geometry import operators as op
from textmesh4d.geometry import primitives as prim
from textmesh4d.geometry.jacobian_field import matrix_to_rotation_6d, rotation_6d_to_matrix


def _mesh():
    v, f = prim.tube(12, 6, radius=0.3, length=1.5)
    return v + torch.tensor([0.4, -0.2, 0.1]), f  # off the origin: the centre matters


def _rotation(axis, angle):
    axis = torch.tensor(axis, dtype=torch.float64)
    axis = axis / axis.norm()
    k = torch.tensor(
        [[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]],
        dtype=torch.float64,
    )
    return torch.linalg.matrix_exp(angle * k)


def _centre(v, f):
    a = op.vertex_areas(v.double(), f)
    return ((a[:, None] * v.double()).sum(0) / a.sum()).to(v.dtype)


def test_zero_parameters_reproduce_the_rest_mesh_in_every_frame():
    v, f = _mesh()
    field = JacobianDeformationField(v, f, num_frames=5)
    static, frames = field()
    assert static.shape == v.shape and frames.shape == (5, *v.shape)
    torch.testing.assert_close(static, v, rtol=0, atol=1e-6)
    torch.testing.assert_close(frames, v.expand(5, -1, -1), rtol=0, atol=1e-6)
    torch.testing.assert_close(field.static_vertices(), v, rtol=0, atol=1e-6)
    torch.testing.assert_close(field.rotation_matrices(), torch.eye(3).expand(5, 3, 3))


def test_rotation_and_translation_parameters_move_the_mesh_rigidly():
    v, f = _mesh()
    v = v.double()
    field = JacobianDeformationField(v, f, num_frames=3)
    rot = _rotation([1.0, 2.0, -0.5], 0.9)
    shift = torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)
    with torch.no_grad():
        field.rotations[1] = matrix_to_rotation_6d(rot)
        field.translations[1] = shift
    _, frames = field()
    c = _centre(v, f)
    torch.testing.assert_close(frames[1], (v - c) @ rot.T + c + shift, rtol=0, atol=1e-10)
    torch.testing.assert_close(frames[0], v, rtol=0, atol=1e-10)
    torch.testing.assert_close(frames[2], v, rtol=0, atol=1e-10)


def test_constant_offsets_scale_static_and_frame_meshes():
    v, f = _mesh()
    v = v.double()
    field = JacobianDeformationField(v, f, num_frames=2)
    stretch = torch.diag(torch.tensor([1.5, 1.0, 0.8], dtype=torch.float64))
    with torch.no_grad():
        field.static_offsets.copy_(
            (stretch - torch.eye(3, dtype=torch.float64)).expand(len(f), 3, 3)
        )
        field.frame_offsets[1] = 0.5 * torch.eye(3, dtype=torch.float64)  # Ĵ_1 = stretch + 0.5 I
    static, frames = field()
    c = _centre(v, f)
    torch.testing.assert_close(static, c + (v - c) @ stretch.T, rtol=0, atol=1e-10)
    torch.testing.assert_close(frames[0], static, rtol=0, atol=1e-10)
    expected = c + (v - c) @ (stretch + 0.5 * torch.eye(3, dtype=torch.float64)).T
    torch.testing.assert_close(frames[1], expected, rtol=0, atol=1e-10)
    torch.testing.assert_close(
        field.frame_jacobians()[1],
        (stretch + 0.5 * torch.eye(3, dtype=torch.float64)).expand(len(f), 3, 3),
    )


def test_forward_uses_one_solve_call(monkeypatch):
    v, f = _mesh()
    solver = PoissonSolver(v, f)
    field = JacobianDeformationField(v, f, num_frames=4, solver=solver)
    calls = []
    original = solver.solve
    monkeypatch.setattr(solver, "solve", lambda j: calls.append(j.shape) or original(j))
    field()
    assert calls == [torch.Size([5, len(f), 3, 3])]


def test_gradients_reach_every_parameter_and_match_finite_differences():
    v, f = prim.icosphere(0)
    v = v.double()
    field = JacobianDeformationField(v, f, num_frames=2)
    torch.manual_seed(3)
    with torch.no_grad():  # a generic point: away from the zero-offset, identity-rotation start
        for p in field.parameters():
            p.add_(0.1 * torch.randn_like(p))
    weights = (
        torch.randn(len(v), 3, dtype=torch.float64),
        torch.randn(2, len(v), 3, dtype=torch.float64),
    )
    static, frames = field()
    ((static * weights[0]).sum() + (frames * weights[1]).sum()).backward()
    for name, p in field.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().max() > 0, name

    names = [n for n, _ in field.named_parameters()]
    params = tuple(p.detach().clone().requires_grad_() for p in field.parameters())

    def outputs(*values):
        static, frames = torch.func.functional_call(field, dict(zip(names, values)), ())
        return static, frames

    assert torch.autograd.gradcheck(outputs, params, eps=1e-6, atol=1e-7)


def test_rotation_6d_round_trip_and_orthonormality():
    rot = torch.stack([_rotation([0.2, 1.0, 0.3], a) for a in (0.1, 1.0, math.pi - 0.01)])
    torch.testing.assert_close(rotation_6d_to_matrix(matrix_to_rotation_6d(rot)), rot)
    m = rotation_6d_to_matrix(torch.randn(100, 6, dtype=torch.float64))
    torch.testing.assert_close(
        m.transpose(1, 2) @ m, torch.eye(3, dtype=torch.float64).expand(100, 3, 3)
    )
    torch.testing.assert_close(torch.linalg.det(m), torch.ones(100, dtype=torch.float64))


def test_bad_arguments_raise_our_errors():
    v, f = _mesh()
    with pytest.raises(ConfigError):
        JacobianDeformationField(v, f, num_frames=0)
    other = PoissonSolver(*prim.icosphere(1))
    with pytest.raises(MeshError):
        JacobianDeformationField(v, f, num_frames=2, solver=other)
