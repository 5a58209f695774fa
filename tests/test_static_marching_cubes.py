"""Marching cubes and clean-up on analytic fields, and the J^s = I round trip of the refinement."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from textmesh4d.errors import MeshError
from textmesh4d.geometry.operators import face_areas
from textmesh4d.static.marching_cubes import (
    MarchingCubesConfig,
    extract_mesh,
    face_components,
    signed_volume,
    weld_vertices,
)
from textmesh4d.static.refine import JacobianRefiner


def sphere_sdf(radius=0.5, center=(0.0, 0.0, 0.0)):
    c = torch.tensor(center)
    return lambda p: (p - c.to(p)).norm(dim=-1) - radius


def two_spheres(p):
    big = (p - torch.tensor([0.4, 0.0, 0.0])).norm(dim=-1) - 0.35
    small = (p + torch.tensor([0.55, 0.0, 0.0])).norm(dim=-1) - 0.15
    return torch.minimum(big, small)


def torus_sdf(p, major=0.55, minor=0.2):
    q = torch.stack([torch.sqrt(p[:, 0] ** 2 + p[:, 2] ** 2) - major, p[:, 1]], -1)
    return q.norm(dim=-1) - minor


@pytest.mark.parametrize("backend", ["pymcubes", "skimage"])
def test_sphere_is_extracted_on_its_radius_with_outward_faces(backend):
    cfg = MarchingCubesConfig(resolution=48, backend=backend, target_faces=0)
    v, f, report = extract_mesh(sphere_sdf(0.5), 1.0, cfg)
    cell = 2.0 / 47
    # vertices lie on the zero level set up to the error of linear interpolation (≪ a cell)
    assert (v.norm(dim=-1) - 0.5).abs().max() < 0.2 * cell
    volume = float(signed_volume(v.double(), f))
    assert volume == pytest.approx(4 / 3 * math.pi * 0.125, rel=0.01)  # positive: normals point out
    assert report.components_found == report.components_kept == 1
    assert report.faces == len(f)


def test_orientation_follows_the_field_for_a_torus():
    v, f, _ = extract_mesh(torus_sdf, 1.0, MarchingCubesConfig(resolution=48, target_faces=0))
    assert float(signed_volume(v.double(), f)) == pytest.approx(
        2 * math.pi**2 * 0.55 * 0.2**2, rel=0.02
    )


def test_largest_component_or_all():
    v, f, report = extract_mesh(
        two_spheres, 1.0, MarchingCubesConfig(resolution=48, target_faces=0)
    )
    assert report.components_found == 2 and report.components_kept == 1
    assert float(signed_volume(v.double(), f)) == pytest.approx(4 / 3 * math.pi * 0.35**3, rel=0.02)
    assert (v[:, 0] > 0).all()  # the big sphere's side
    v_all, f_all, report_all = extract_mesh(
        two_spheres, 1.0, MarchingCubesConfig(resolution=48, components="all", target_faces=0)
    )
    assert report_all.components_kept == 2
    assert len(np.unique(face_components(f_all.numpy(), len(v_all)))) == 2


def test_decimation_reaches_the_target_and_keeps_the_shape():
    v, f, _ = extract_mesh(
        sphere_sdf(0.5), 1.0, MarchingCubesConfig(resolution=64, target_faces=1000)
    )
    assert 900 <= len(f) <= 1000
    assert float(signed_volume(v.double(), f)) == pytest.approx(4 / 3 * math.pi * 0.125, rel=0.02)
    assert (v.norm(dim=-1) - 0.5).abs().max() < 0.01


def test_slivers_are_welded_away():
    # the sphere passes exactly through grid corners: marching cubes puts several vertices on
    # one point there and makes zero-area slivers, which the clean-up must remove
    v, f, report = extract_mesh(
        sphere_sdf(0.5), 1.0, MarchingCubesConfig(resolution=41, target_faces=0, weld_fraction=0.05)
    )
    assert report.welded_vertices > 0 and report.degenerate_faces_removed > 0
    cell = 2.0 / 40
    assert face_areas(v.double(), f).min() > 1e-6 * cell**2
    d = torch.cdist(v.double(), v.double()) + torch.eye(len(v), dtype=torch.float64)
    assert d.min() > 0.05 * cell


def test_weld_merges_within_tolerance_only():
    v = np.array([[0, 0, 0], [0.001, 0, 0], [1, 0, 0], [0, 1, 0], [0, 1.0015, 0]], dtype=float)
    f = np.array([[0, 2, 3], [1, 2, 4]])
    nv, nf, merged = weld_vertices(v, f, 0.002)
    assert merged == 2 and len(nv) == 3
    assert np.array_equal(nf[0], nf[1])
    assert np.allclose(nv[nf[0, 0]], [0.0005, 0, 0])


def test_a_field_without_surface_is_an_error():
    with pytest.raises(MeshError, match="no zero crossing"):
        extract_mesh(lambda p: p.norm(dim=-1) + 1.0, 1.0, MarchingCubesConfig(resolution=16))


@pytest.mark.parametrize(
    ("field", "components", "target"),
    [(sphere_sdf(0.5), "largest", 0), (torus_sdf, "largest", 1500), (two_spheres, "all", 0)],
)
def test_marching_cubes_then_identity_refinement_gives_the_mesh_back(field, components, target):
    # J^s = I + 0 through the Poisson solve returns V_0 (two components: one pin each)
    v, f, _ = extract_mesh(
        field, 1.0, MarchingCubesConfig(resolution=40, components=components, target_faces=target)
    )
    refiner = JacobianRefiner(v, f)
    assert torch.equal(refiner.static_jacobians(), torch.eye(3).expand(len(f), 3, 3))
    out = refiner.vertices()
    assert out.dtype == v.dtype
    assert (out - v).abs().max() < 1e-5
