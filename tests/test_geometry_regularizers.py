"""Regularizers: G-SR, ARAP (L-SR), smoothness, dof — against analytic values, finite
differences and a per-vertex loop reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from textmesh4d.errors import MeshError
from textmesh4d.geometry.primitives import grid, icosphere, torus, tube
from textmesh4d.geometry.regularizers import (
    ArapRegularizer,
    arap_energy,
    dof_loss,
    gsr_loss,
    safe_frobenius_norm,
    smoothness_loss,
)
from textmesh4d.geometry.sampling import sample_surface


def random_rotations(n: int, dtype=torch.float64) -> torch.Tensor:
    """(n,3,3) proper rotations from QR of Gaussian matrices."""
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[:, None, :]
    q = torch.where(torch.linalg.det(q)[:, None, None] < 0, q * torch.tensor([1.0, 1.0, -1.0]), q)
    return q.to(dtype)


def meshes():
    return {
        "icosphere": icosphere(2),
        "open_grid": grid(6, 5),
        "torus": torus(12, 8),
        "open_tube": tube(10, 4, capped=False),
    }


# ---------------------------------------------------------------- ARAP


@pytest.mark.parametrize("name", ["icosphere", "open_grid", "torus", "open_tube"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_arap_is_zero_under_rigid_motion(name, dtype):
    v, f = meshes()[name]
    v = v.to(dtype)
    rot = random_rotations(4, dtype)
    shift = torch.randn(4, 1, 3, dtype=dtype)
    frames = v[None] @ rot.mT + shift  # (4,V,3)
    for clamp in (True, False):
        reg = ArapRegularizer(v, f, clamp_negative=clamp)
        energies = reg.per_frame(frames)
        assert energies.shape == (4,)
        assert energies.abs().max().item() <= 1e-8
        # The optimal rotations are the applied ones.
        assert torch.allclose(
            reg.rotations(frames), rot[:, None].expand(-1, v.shape[0], -1, -1), atol=1e-4
        )


@pytest.mark.parametrize("name", ["icosphere", "open_grid"])
def test_arap_grows_monotonically_under_stretch(name):
    v, f = meshes()[name]
    v = v.double()
    reg = ArapRegularizer(v, f)
    rot = random_rotations(1)[0]
    stretches = [0.0, 0.05, 0.1, 0.3, 0.6, 1.0]
    frames = torch.stack(
        [(v * torch.tensor([1.0 + s, 1.0, 1.0 - 0.3 * s])) @ rot.T for s in stretches]
    )
    energy = reg.per_frame(frames)
    assert energy[0].abs() <= 1e-8
    assert bool((energy[1:] > energy[:-1]).all())


def test_arap_uniform_scale_has_known_energy():
    # R = I is optimal for a uniform scale s (non-negative weights), so
    # E = (s − 1)² Σ_j Σ_k w_jk ‖e_jk‖², each undirected edge counted from both ends.
    v, f = icosphere(2)
    v = v.double()
    reg = ArapRegularizer(v, f)
    e = v[reg.edges[:, 0]] - v[reg.edges[:, 1]]
    base = 2.0 * (reg.weights * (e * e).sum(-1)).sum()
    for s in (0.5, 1.5, 2.0):
        assert torch.allclose(reg(v[None] * s), (s - 1.0) ** 2 * base, rtol=1e-10)


def test_arap_rotations_stay_proper_for_mirrored_frames():
    # The best orthogonal map of a mirrored neighbourhood is a reflection; the fix keeps
    # det R = +1. A plane mirrored within itself is a half turn: still zero energy.
    mirror = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    for (v, f), flat in ((grid(6, 5), True), (icosphere(2), False)):
        v = v.double()
        reg = ArapRegularizer(v, f)
        frames = (v * mirror)[None]
        det = torch.linalg.det(reg.rotations(frames))
        assert torch.allclose(det, torch.ones_like(det), atol=1e-10)
        energy = reg(frames).item()
        assert (energy <= 1e-8) if flat else (energy > 1e-2)


def reference_arap(
    rest: np.ndarray, frames: np.ndarray, faces: np.ndarray, clamp: bool
) -> np.ndarray:
    """Per-vertex loop: cotangent weights face by face, SVD rotation vertex by vertex."""
    weights: dict[tuple[int, int], float] = {}
    for tri in faces:
        for c in range(3):
            o, a, b = tri[c], tri[(c + 1) % 3], tri[(c + 2) % 3]
            u, w = rest[a] - rest[o], rest[b] - rest[o]
            cot = float(u @ w) / float(np.linalg.norm(np.cross(u, w)))
            key = (min(a, b), max(a, b))
            weights[key] = weights.get(key, 0.0) + 0.5 * cot
    if clamp:
        weights = {k: max(w, 0.0) for k, w in weights.items()}
    neighbours: dict[int, list[tuple[int, float]]] = {j: [] for j in range(len(rest))}
    for (a, b), w in weights.items():
        neighbours[a].append((b, w))
        neighbours[b].append((a, w))
    out = []
    for frame in frames:
        total = 0.0
        for j in range(len(rest)):
            s = np.zeros((3, 3))
            for k, w in neighbours[j]:
                s += w * np.outer(rest[j] - rest[k], frame[j] - frame[k])
            u, _, vt = np.linalg.svd(s)
            r = vt.T @ u.T
            if np.linalg.det(r) < 0:
                u[:, 2] *= -1
                r = vt.T @ u.T
            for k, w in neighbours[j]:
                d = (frame[j] - frame[k]) - r @ (rest[j] - rest[k])
                total += w * float(d @ d)
        out.append(total)
    return np.array(out)


@pytest.mark.parametrize("clamp", [True, False])
def test_arap_matches_loop_reference(clamp):
    v, f = grid(4, 3)
    gen = torch.Generator().manual_seed(3)
    # Jitter in the plane and out of it: obtuse angles, some negative cotangent weights.
    v = v.double() + 0.15 * torch.randn(v.shape, generator=gen, dtype=torch.float64)
    frames = v[None] + 0.2 * torch.randn((3, *v.shape), generator=gen, dtype=torch.float64)
    reg = ArapRegularizer(v, f, clamp_negative=clamp)
    assert bool((reg.weights < 0).any()) != clamp  # the mesh really has negative weights
    expected = reference_arap(v.numpy(), frames.numpy(), f.numpy(), clamp)
    np.testing.assert_allclose(reg.per_frame(frames).numpy(), expected, rtol=1e-10, atol=1e-12)
    assert math.isclose(reg(frames).item(), expected.sum(), rel_tol=1e-10)


def test_arap_gradient_matches_finite_differences():
    # Detached rotations are optimal, so the gradient is that of min_R E (envelope theorem).
    v, f = icosphere(1)
    v = v.double()
    reg = ArapRegularizer(v, f)
    frames = (v + 0.1 * torch.randn(v.shape, dtype=torch.float64))[None].requires_grad_(True)
    (grad,) = torch.autograd.grad(reg(frames), frames)
    direction = torch.randn_like(frames)
    h = 1e-6
    with torch.no_grad():
        fd = (reg(frames + h * direction) - reg(frames - h * direction)) / (2 * h)
    assert math.isclose((grad * direction).sum().item(), fd.item(), rel_tol=1e-6)


def test_arap_pure_function_equals_class_and_checks_shapes():
    v, f = icosphere(1)
    reg = ArapRegularizer(v, f)
    frames = v[None] * torch.tensor([1.2, 1.0, 0.9])
    assert torch.equal(arap_energy(frames, v, reg.edges, reg.weights), reg(frames))
    with pytest.raises(MeshError):
        reg(v)  # (V,3) instead of (L,V,3)


# ---------------------------------------------------------------- G-SR


def test_gsr_matches_formula_on_known_case():
    num_frames, num_faces = 2, 3
    static = torch.randn(num_faces, 3, 3, dtype=torch.float64)
    unit = torch.randn(num_frames, num_faces, 3, 3, dtype=torch.float64)
    unit = unit / unit.square().sum((-2, -1), keepdim=True).sqrt()  # Frobenius norm 1
    scales = torch.tensor([[0.0, 0.5, 1.0], [2.0, 0.25, 0.0]], dtype=torch.float64)
    jac = static + scales[..., None, None] * unit
    expected = sum(math.exp(d) * d for d in scales.flatten().tolist())
    assert math.isclose(gsr_loss(jac, static).item(), expected, rel_tol=1e-12)
    assert math.isclose(gsr_loss(jac, static, reduction="mean").item(), expected / 6, rel_tol=1e-12)


def test_gsr_gradient_is_finite_and_zero_at_static():
    static = torch.randn(5, 3, 3)
    jac = static.expand(2, -1, -1, -1).clone().requires_grad_(True)
    loss = gsr_loss(jac, static)
    loss.backward()
    assert loss.item() == 0.0
    assert torch.isfinite(jac.grad).all() and jac.grad.abs().max().item() == 0.0
    # Mixed: faces at 0 keep a zero gradient, the others the exact one.
    delta = torch.zeros(2, 5, 3, 3)
    delta[0, 1, 0, 2] = 0.3
    jac = (static + delta).requires_grad_(True)
    gsr_loss(jac, static).backward()
    assert torch.isfinite(jac.grad).all()
    assert jac.grad[1].abs().max().item() == 0.0
    # d/dx exp(|x|)|x| = exp(x)(1 + x) for x > 0
    assert math.isclose(jac.grad[0, 1, 0, 2].item(), math.exp(0.3) * 1.3, rel_tol=1e-5)


def test_gsr_matches_finite_differences_away_from_zero():
    static = torch.randn(4, 3, 3, dtype=torch.float64)
    jac = (static + 0.3 * torch.randn(3, 4, 3, 3, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda j: gsr_loss(j, static), (jac,))
    assert torch.autograd.gradcheck(lambda j: gsr_loss(j, static, reduction="mean"), (jac,))


def test_safe_norm_equals_frobenius_norm():
    x = torch.randn(7, 3, 3, dtype=torch.float64)
    x[2] = 0.0
    assert torch.allclose(safe_frobenius_norm(x), torch.linalg.matrix_norm(x), rtol=1e-14)


# ---------------------------------------------------------------- smoothness


def test_smoothness_is_zero_for_constant_sequence():
    jac = torch.randn(1, 6, 3, 3).expand(4, -1, -1, -1)
    t = torch.randn(1, 3).expand(4, -1)
    r = torch.randn(1, 6).expand(4, -1)
    assert smoothness_loss(jac, t, r).item() == 0.0
    assert smoothness_loss(jac[:1], t[:1], r[:1]).item() == 0.0  # L = 1


def test_smoothness_hand_computed():
    num_faces = 2
    jac = torch.zeros(2, num_faces, 3, 3, dtype=torch.float64)
    jac[1, 0, 0, 1] = 0.5
    jac[1, 1, 2, 2] = -0.25  # ‖ΔJ‖₁ = 0.75, / |F| = 0.375
    t = torch.tensor([[0.0, 0.0, 0.0], [1.0, -2.0, 0.5]], dtype=torch.float64)  # 3.5
    r = torch.tensor([[0.1, 0.2, 0.0, 0.0, 1.0, 0.0], [0.0, 0.2, 0.3, 0.0, 1.0, 0.0]],
                     dtype=torch.float64)  # fmt: skip  # 0.1 + 0.3 = 0.4
    assert math.isclose(smoothness_loss(jac, t, r).item(), 0.375 + 3.5 + 0.4, rel_tol=1e-12)
    # Three frames going back to the start: two equal steps, divided by L − 1 = 2.
    jac3, t3, r3 = torch.cat([jac, jac[:1]]), torch.cat([t, t[:1]]), torch.cat([r, r[:1]])
    assert math.isclose(smoothness_loss(jac3, t3, r3).item(), 0.375 + 3.5 + 0.4, rel_tol=1e-12)


# ---------------------------------------------------------------- dof


def test_dof_zero_at_rest_and_translation_gives_squared_norm():
    v, f = icosphere(2)
    v = v.double()
    fi, bary = sample_surface(v, f, 500, generator=torch.Generator().manual_seed(1))
    assert dof_loss(v[None], v, f, fi, bary).item() == 0.0
    d1 = torch.tensor([0.3, -0.4, 1.2], dtype=torch.float64)
    d2 = torch.tensor([0.0, 2.0, 0.0], dtype=torch.float64)
    assert math.isclose(dof_loss(v[None] + d1, v, f, fi, bary).item(), 1.69, rel_tol=1e-12)
    frames = torch.stack([v + d1, v + d2])
    assert math.isclose(dof_loss(frames, v, f, fi, bary).item(), (1.69 + 4.0) / 2, rel_tol=1e-12)
