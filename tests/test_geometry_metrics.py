"""Sequence metrics, each on a case with a known answer."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from textmesh4d.errors import MeshError
from textmesh4d.geometry.metrics import (
    MetricsConfig,
    chamfer_distance,
    edge_length_distortion,
    face_area_distortion,
    flipped_face_fraction,
    is_closed,
    rigid_alignment,
    self_intersecting_faces,
    self_intersection_fraction,
    sequence_metrics,
    signed_volume,
    temporal_jitter,
    triangles_intersect,
    volume_ratio,
)
from textmesh4d.geometry.primitives import box, grid, icosphere, torus, tube


def rotation_about(axis, angle: float) -> torch.Tensor:
    k = torch.tensor(axis, dtype=torch.float64)
    k = k / k.norm()
    kx = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=torch.float64)
    return (
        torch.eye(3, dtype=torch.float64) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx
    )


# ---------------------------------------------------------------- Chamfer


def test_chamfer_known_values():
    a = torch.tensor([[0.0, 0.0, 0.0]])
    b = torch.tensor([[1.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    assert chamfer_distance(a, b) == pytest.approx(1.0 + (1.0 + 9.0) / 2)
    lattice = torch.stack(torch.meshgrid(*[torch.arange(8.0)] * 3, indexing="ij"), -1).reshape(
        -1, 3
    )
    assert chamfer_distance(lattice, lattice) == 0.0
    d = torch.tensor([0.1, -0.05, 0.2])  # well below half the spacing: each point's copy is nearest
    assert chamfer_distance(lattice, lattice + d) == pytest.approx(2 * float(d @ d), rel=1e-6)


def test_chamfer_matches_brute_force():
    a, b = torch.randn(300, 3, dtype=torch.float64), torch.randn(200, 3, dtype=torch.float64)
    d2 = torch.cdist(a, b) ** 2
    expected = d2.min(1).values.mean() + d2.min(0).values.mean()
    assert chamfer_distance(a, b) == pytest.approx(expected.item(), rel=1e-10)
    with pytest.raises(MeshError):
        chamfer_distance(a[:0], b)


# ---------------------------------------------------------------- distortion, flips, volume


@pytest.mark.parametrize("s", [0.5, 1.3])
def test_uniform_scale_after_rigid_motion(s):
    v, f = icosphere(2)
    v = v.double()
    rot = rotation_about([1.0, 2.0, -0.5], 0.7)
    frames = torch.stack([v @ rot.T + torch.tensor([0.3, -1.0, 2.0]), s * v @ rot.T])
    np.testing.assert_allclose(edge_length_distortion(frames, v, f), [0.0, abs(s - 1)], atol=1e-12)
    np.testing.assert_allclose(
        face_area_distortion(frames, v, f), [0.0, abs(s * s - 1)], atol=1e-12
    )
    np.testing.assert_allclose(volume_ratio(frames, v, f), [1.0, s**3], rtol=1e-12)
    assert flipped_face_fraction(frames, v, f).tolist() == [0.0, 0.0]
    m = sequence_metrics(frames, v, f, config=MetricsConfig(self_intersections=False))
    assert m["arap_energy"][0] < 1e-10
    assert m["arap_energy_normalized"][1] == pytest.approx((s - 1) ** 2, rel=1e-9)


def test_rigid_alignment_recovers_the_motion():
    v, f = torus(12, 8)
    v = v.double()
    rot = rotation_about([0.2, 1.0, 0.3], 2.5)
    t = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    r, tr = rigid_alignment((v @ rot.T + t)[None], v)
    assert torch.allclose(r[0], rot, atol=1e-12) and torch.allclose(tr[0], t, atol=1e-12)


def folded_grid(alpha: float = 4.0):
    """grid(8, 4) on [−1,1]² with the part x > 0.5 folded back over x ∈ [0, 0.5].

    The flap x ↦ 1 − x, z = α(x − 0.5)(x − 0.8) dips under the sheet and comes up through
    it inside the column x ∈ [0, 0.25]: the two flap columns (16 of 64 faces) are flipped,
    and that base column and the outer flap column (8 + 8 faces) intersect.
    """
    v, f = grid(8, 4)
    v = v.double()
    x = v[:, 0].clone()
    flap = x > 0.5 + 1e-9
    v[flap, 0] = 1.0 - x[flap]
    v[flap, 2] = alpha * (x[flap] - 0.5) * (x[flap] - 0.8)
    return v, f


def test_folded_grid_flips_and_intersects_a_quarter():
    rest, f = grid(8, 4)
    v, _ = folded_grid()
    assert flipped_face_fraction(v[None], rest.double(), f).item() == 0.25
    hit = self_intersecting_faces(v, f)
    centroid_x = rest[f].mean(1)[:, 0]
    expected = ((centroid_x > 0) & (centroid_x < 0.25)) | (centroid_x > 0.75)
    assert torch.equal(hit, expected)
    assert self_intersection_fraction(v[None], f).item() == 0.25


def test_mirrored_flat_grid_is_a_rigid_motion():
    # Mirroring a plane within itself equals a half turn about an in-plane axis: no flips.
    v, f = grid(5, 5)
    mirrored = v * torch.tensor([-1.0, 1.0, 1.0])
    assert flipped_face_fraction(mirrored[None], v, f).item() == 0.0


def test_volume_of_box_and_open_mesh():
    v, f = box((1.0, 2.0, 3.0), segments=2)
    assert is_closed(f) and signed_volume(v, f).item() == pytest.approx(6.0, rel=1e-6)
    assert signed_volume(v, f[:, [0, 2, 1]]).item() == pytest.approx(-6.0, rel=1e-6)
    vg, fg = grid(3, 3)
    assert not is_closed(fg) and volume_ratio(vg[None], vg, fg) is None
    vt, ft = tube(8, 3, capped=False)
    assert not is_closed(ft)


# ---------------------------------------------------------------- jitter


def test_jitter_zero_for_constant_velocity_and_known_for_rotation():
    v, f = icosphere(1)
    v = v.double()
    steps = torch.arange(5, dtype=torch.float64)[:, None, None]
    frames = v[None] @ rotation_about([1.0, 0.0, 1.0], 0.4).T + steps * torch.tensor(
        [0.1, 0.2, -0.3]
    )
    assert temporal_jitter(frames).abs().max().item() < 1e-14
    assert temporal_jitter(frames[:2]).numel() == 0
    assert flipped_face_fraction(frames, v, f).abs().sum().item() == 0.0
    # Constant angular velocity ω about Y: |a| = 2(1 − cos ω)·r, r the distance to the axis.
    omega = 0.3
    spin = torch.stack([v @ rotation_about([0.0, 1.0, 0.0], omega * i).T for i in range(4)])
    radius = v[:, [0, 2]].norm(dim=-1).mean().item()
    np.testing.assert_allclose(
        temporal_jitter(spin), [2 * (1 - math.cos(omega)) * radius] * 2, rtol=1e-12
    )


# ---------------------------------------------------------------- self-intersections


def test_two_triangles():
    t = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=torch.float64)
    crossing = torch.tensor(
        [[0.5, 0.5, -1.0], [0.5, 0.5, 1.0], [1.5, -1.0, 0.0]], dtype=torch.float64
    )
    above = crossing + torch.tensor([0.0, 0.0, 1.5], dtype=torch.float64)
    coplanar = t + torch.tensor([0.5, 0.5, 0.0], dtype=torch.float64)
    coplanar_apart = t + torch.tensor([3.0, 0.0, 0.0], dtype=torch.float64)
    first = t.expand(4, 3, 3)
    second = torch.stack([crossing, above, coplanar, coplanar_apart])
    assert triangles_intersect(first, second).tolist() == [True, False, True, False]
    v = torch.cat([t, crossing])
    assert self_intersecting_faces(v, torch.tensor([[0, 1, 2], [3, 4, 5]])).tolist() == [True, True]
    v = torch.cat([t, above])
    assert self_intersecting_faces(v, torch.tensor([[0, 1, 2], [3, 4, 5]])).tolist() == [
        False,
        False,
    ]


def test_sheet_crossing_a_grid():
    # A grid(4,4) on [−1,1]² (spacing 0.5) cut by a large quad in the plane y = 0.1: the
    # 8 faces of the row y ∈ [0, 0.5] and both faces of the quad intersect.
    v, f = grid(4, 4)
    quad = torch.tensor([[-2.0, 0.1, -1.0], [2.0, 0.1, -1.0], [2.0, 0.1, 1.0], [-2.0, 0.1, 1.0]])
    vertices = torch.cat([v, quad])
    faces = torch.cat([f, torch.tensor([[0, 1, 2], [0, 2, 3]]) + v.shape[0]])
    hit = self_intersecting_faces(vertices, faces)
    centroid_y = vertices[faces].mean(1)[:, 1]
    expected = (centroid_y > 0) & (centroid_y < 0.5)
    expected[-2:] = True
    assert torch.equal(hit, expected) and hit.sum().item() == 10


@pytest.mark.parametrize("name", ["icosphere", "torus", "box"])
def test_clean_closed_meshes_do_not_self_intersect(name):
    v, f = {"icosphere": icosphere(3), "torus": torus(32, 16), "box": box(segments=4)}[name]
    assert not self_intersecting_faces(v, f).any()


def reference_hits(corners: np.ndarray) -> np.ndarray:
    """All pairs, edge-through-triangle tests by signed volumes (generic position only)."""
    n = len(corners)
    a, b = np.triu_indices(n, 1)

    def orient(p, q, r, s):
        return np.einsum("...i,...i->...", np.cross(q - p, r - p), s - p)

    def edge_hits(tri, other):  # any edge of `other` through `tri`
        x, y, z = tri[:, 0], tri[:, 1], tri[:, 2]
        hit = np.zeros(len(tri), dtype=bool)
        for i in range(3):
            p, q = other[:, i], other[:, (i + 1) % 3]
            straddle = orient(x, y, z, p) * orient(x, y, z, q) < 0
            s1, s2, s3 = orient(p, q, x, y), orient(p, q, y, z), orient(p, q, z, x)
            inside = ((s1 > 0) & (s2 > 0) & (s3 > 0)) | ((s1 < 0) & (s2 < 0) & (s3 < 0))
            hit |= straddle & inside
        return hit

    pair_hit = edge_hits(corners[a], corners[b]) | edge_hits(corners[b], corners[a])
    out = np.zeros(n, dtype=bool)
    out[a[pair_hit]] = True
    out[b[pair_hit]] = True
    return out


def test_self_intersections_match_all_pairs_reference():
    gen = torch.Generator().manual_seed(7)
    centers = torch.rand(400, 1, 3, generator=gen, dtype=torch.float64)
    corners = centers + 0.06 * torch.randn(400, 3, 3, generator=gen, dtype=torch.float64)
    faces = torch.arange(1200).reshape(400, 3)
    hit = self_intersecting_faces(corners.reshape(-1, 3), faces)
    expected = reference_hits(corners.numpy())
    assert 20 < expected.sum() < 380  # a real mix of both answers
    assert hit.numpy().tolist() == expected.tolist()


# ---------------------------------------------------------------- everything


def test_sequence_metrics_with_ground_truth_is_json_ready():
    v, f = icosphere(2)
    v = v.double()
    steps = torch.arange(3, dtype=torch.float64)[:, None, None]
    frames = v[None] * (1.0 + 0.1 * steps)
    cfg = MetricsConfig(num_samples=2000)
    same = sequence_metrics(frames, v, f, frames, config=cfg)
    assert same["chamfer"] == [0.0, 0.0, 0.0] and same["vertex_error"] == [0.0, 0.0, 0.0]
    d = torch.tensor([0.0, 3e-5, 4e-5], dtype=torch.float64)
    moved = sequence_metrics(frames, v, f, frames + d, config=cfg)
    np.testing.assert_allclose(moved["vertex_error"], [5e-5] * 3, rtol=1e-9)
    # Same draw on both: each sample's nearest neighbour is its own shifted copy here.
    np.testing.assert_allclose(moved["chamfer"], [2 * 5e-5**2] * 3, rtol=1e-6)
    np.testing.assert_allclose(moved["edge_distortion"], [0.0, 0.1, 0.2], atol=1e-12)
    assert moved["edge_distortion_mean"] == pytest.approx(0.1)
    np.testing.assert_allclose(moved["volume_ratio"], [1.0, 1.1**3, 1.2**3], rtol=1e-12)
    assert moved["self_intersection_fraction"] == [0.0, 0.0, 0.0]
    assert moved["jitter"] == [0.0] or moved["jitter"][0] < 1e-14
    json.loads(json.dumps(moved))
    assert all(isinstance(x, float) for x in moved["arap_energy"])
    pts = sequence_metrics(frames, v, f, gt_points=[frame for frame in frames], config=cfg)
    assert pts["chamfer_mean"] > 0 and "vertex_error" not in pts
    open_grid = sequence_metrics(grid(3, 3)[0][None], *grid(3, 3))
    assert open_grid["volume_ratio"] is None and open_grid["jitter_mean"] is None
    with pytest.raises(MeshError):
        sequence_metrics(frames, v, f, frames, gt_points=list(frames))
    with pytest.raises(MeshError):
        sequence_metrics(frames[:, :10], v, f)
