"""Surface sampling: area weighting, uniformity inside a triangle, interpolation."""

from __future__ import annotations

import pytest
import torch

from textmesh4d.errors import MeshError
from textmesh4d.geometry.primitives import icosphere
from textmesh4d.geometry.sampling import interpolate_points, sample_surface


def test_faces_are_drawn_in_proportion_to_area():
    # Two triangles of areas 0.5 and 1.5.
    v = torch.tensor(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 1], [8, 0, 1], [5, 1, 1]], dtype=torch.float64
    )
    f = torch.tensor([[0, 1, 2], [3, 4, 5]])
    fi, bary = sample_surface(v, f, 40000, generator=torch.Generator().manual_seed(0))
    assert fi.shape == (40000,) and bary.shape == (40000, 3) and bary.dtype == torch.float64
    share = (fi == 1).double().mean().item()
    assert abs(share - 0.75) < 0.01  # binomial std ≈ 0.002


def test_points_are_uniform_inside_a_triangle():
    v = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2]])
    fi, bary = sample_surface(v, f, 40000, generator=torch.Generator().manual_seed(1))
    assert bool((bary >= 0).all()) and torch.allclose(
        bary.sum(-1), torch.ones(40000, dtype=torch.float64)
    )
    p = interpolate_points(v, f, fi, bary)
    # Uniform density: centroid (1/3, 1/3), and each of the 4 midpoint sub-triangles gets 1/4.
    assert torch.allclose(
        p[:, :2].mean(0), torch.tensor([1 / 3, 1 / 3], dtype=torch.float64), atol=0.005
    )
    central = ((p[:, 0] < 0.5) & (p[:, 1] < 0.5) & (p[:, 0] + p[:, 1] > 0.5)).double().mean().item()
    assert abs(central - 0.25) < 0.01


def test_samples_are_reproducible_and_lie_on_the_surface():
    v, f = icosphere(1)
    a = sample_surface(v, f, 100, generator=torch.Generator().manual_seed(5))
    b = sample_surface(v, f, 100, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    # A corner barycentric gives back the vertex.
    fi = torch.tensor([0, 0, 0])
    corner = torch.eye(3)
    assert torch.equal(interpolate_points(v, f, fi, corner), v[f[0]])


def test_interpolation_keeps_the_frame_batch():
    v, f = icosphere(1)
    frames = v[None] * torch.tensor([1.0, 2.0, 3.0])[:, None, None]
    fi, bary = sample_surface(v, f, 64, generator=torch.Generator().manual_seed(2))
    batched = interpolate_points(frames, f, fi, bary)
    assert batched.shape == (3, 64, 3)
    for i in range(3):
        assert torch.allclose(batched[i], interpolate_points(frames[i], f, fi, bary))


def test_bad_input_is_a_mesh_error():
    v = torch.zeros(3, 3)
    f = torch.tensor([[0, 1, 2]])
    with pytest.raises(MeshError):
        sample_surface(v, f, 10)  # zero area
    with pytest.raises(MeshError):
        sample_surface(icosphere(0)[0], icosphere(0)[1], 0)
