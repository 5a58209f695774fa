"""Cameras: orbit positions, look-at frames, intrinsics/extrinsics round trips, projection."""

from __future__ import annotations

import math

import pytest
import torch

from textmesh4d.errors import RenderError
from textmesh4d.render.camera import Cameras, fov_to_focal, look_at_c2w


def test_orbit_positions_follow_the_documented_convention():
    e = torch.tensor([0.0, 0.0, 90.0, 30.0, -20.0])
    a = torch.tensor([0.0, 90.0, 0.0, 45.0, -120.0])
    cams = Cameras.orbit(e, a, distance=2.5, fov_deg=40.0, resolution=(64, 48))
    er, ar = torch.deg2rad(e), torch.deg2rad(a)
    expected = 2.5 * torch.stack([er.cos() * ar.sin(), er.sin(), er.cos() * ar.cos()], -1)
    torch.testing.assert_close(cams.eye, expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(
        cams.eye[:3], torch.tensor([[0, 0, 2.5], [2.5, 0, 0], [0, 2.5, 0.0]]), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(cams.elevation_deg, e, atol=1e-3, rtol=0)
    torch.testing.assert_close(cams.azimuth_deg[[0, 1, 3, 4]], a[[0, 1, 3, 4]], atol=1e-3, rtol=0)
    torch.testing.assert_close(cams.distance, torch.full((5,), 2.5), atol=1e-5, rtol=0)
    torch.testing.assert_close(cams.fov_y_deg, torch.full((5,), 40.0), atol=1e-4, rtol=0)


def test_look_at_frames_are_orthonormal_and_face_the_target():
    g = torch.Generator().manual_seed(1)
    eye = torch.randn(16, 3, generator=g, dtype=torch.float64) * 3
    target = torch.randn(16, 3, generator=g, dtype=torch.float64)
    eye[0] = torch.tensor([0.0, 3.0, 0.0], dtype=torch.float64)  # straight down: degenerate up
    target[0] = 0.0
    c2w = look_at_c2w(eye, target)
    r = c2w[:, :3, :3]
    torch.testing.assert_close(
        r.transpose(1, 2) @ r, torch.eye(3, dtype=torch.float64).expand(16, 3, 3)
    )
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(16, dtype=torch.float64))
    forward = torch.nn.functional.normalize(target - eye, dim=-1)
    torch.testing.assert_close(-r[:, :, 2], forward)
    assert (r[1:, 1, 1] >= 0).all()  # camera up has a non-negative world-up component
    torch.testing.assert_close(c2w[:, :3, 3], eye)


@pytest.mark.parametrize("convention", ["opengl", "opencv"])
def test_intrinsics_extrinsics_round_trip(convention):
    cams = Cameras.sample_orbit(6, generator=torch.Generator().manual_seed(3), resolution=(40, 60))
    cams = Cameras(
        cams.c2w,
        cams.focal * torch.tensor([1.1, 1.0]),
        cams.principal + 1.5,
        cams.resolution,
        0.05,
        20.0,
    )
    back = Cameras.from_intrinsics_extrinsics(
        cams.intrinsics(),
        cams.extrinsics(convention),
        cams.resolution,
        convention=convention,
        near=0.05,
        far=20.0,
    )
    torch.testing.assert_close(back.c2w, cams.c2w, atol=1e-5, rtol=0)
    torch.testing.assert_close(back.focal, cams.focal)
    torch.testing.assert_close(back.principal, cams.principal)
    again = Cameras.from_dict(cams.to_dict())
    torch.testing.assert_close(again.c2w, cams.c2w, atol=1e-5, rtol=0)
    torch.testing.assert_close(
        again.full_projection(), cams.full_projection(), atol=1e-4, rtol=1e-4
    )


def test_opencv_extrinsics_map_points_to_positive_depth_and_downward_rows():
    cams = Cameras.orbit(0.0, 0.0, 3.0, 50.0, (32, 32))
    w2c_cv = cams.extrinsics("opencv")[0]
    # above the target: camera +Y in OpenGL, −Y in OpenCV
    above = torch.tensor([0.0, 0.5, 0.0, 1.0])
    cam = w2c_cv @ above
    assert cam[2] == pytest.approx(3.0, abs=1e-5) and cam[1] == pytest.approx(-0.5, abs=1e-5)


def test_projection_of_known_points_to_known_pixels():
    h, w, fov, d = 48, 64, 60.0, 4.0
    cams = Cameras.orbit(0.0, 0.0, d, fov, (h, w))
    f = fov_to_focal(fov, h)
    # camera at +Z looking at the origin: world x right, y up
    pts = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.3, -0.2, 1.0]])
    uv, depth = cams.project(pts)
    z = d - pts[:, 2]
    expected = torch.stack([w / 2 + f * pts[:, 0] / z, h / 2 - f * pts[:, 1] / z], -1)
    torch.testing.assert_close(uv[0], expected, atol=1e-4, rtol=0)
    torch.testing.assert_close(depth[0], z)
    # the clip-space route lands on the same pixels: NDC x = 2u/W − 1, y = 1 − 2v/H
    clip = cams.transform_points(pts)[0]
    ndc = clip[:, :2] / clip[:, 3:]
    torch.testing.assert_close(ndc[:, 0], 2 * expected[:, 0] / w - 1, atol=1e-5, rtol=0)
    torch.testing.assert_close(ndc[:, 1], 1 - 2 * expected[:, 1] / h, atol=1e-5, rtol=0)
    torch.testing.assert_close(clip[:, 3], z)
    # z_ndc is −1 at the near plane and +1 at the far plane
    ends = torch.tensor([[0.0, 0.0, d - cams.near], [0.0, 0.0, d - cams.far]])
    c = cams.transform_points(ends)[0]
    torch.testing.assert_close(c[:, 2] / c[:, 3], torch.tensor([-1.0, 1.0]), atol=1e-4, rtol=0)


def test_with_resolution_keeps_the_field_of_view():
    cams = Cameras.orbit(10.0, 20.0, 2.0, 35.0, (32, 48))
    big = cams.with_resolution((64, 96))
    torch.testing.assert_close(big.fov_y_deg, cams.fov_y_deg)
    p = torch.tensor([[0.1, 0.2, -0.1]])
    torch.testing.assert_close(big.project(p)[0], 2 * cams.project(p)[0], atol=1e-4, rtol=0)
    assert math.isclose(float(big.principal[0, 0]), 48.0)


def test_bad_camera_input_raises_render_error():
    with pytest.raises(RenderError):
        Cameras.from_intrinsics_extrinsics(
            torch.eye(3)[None], torch.eye(4)[None], (8, 8), convention="dx"
        )
    with pytest.raises(RenderError):
        Cameras(torch.eye(4)[None], torch.ones(1, 2), torch.ones(1, 2), (8, 8), near=1.0, far=0.5)
