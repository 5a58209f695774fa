"""Procedural motions: known geometric invariants of bend, twist, wave and hop."""

from __future__ import annotations

import math

import pytest
import torch

from textmesh4d.dynamic.motions import MOTIONS, apply_motion, rotation_about_axis
from textmesh4d.errors import ConfigError
from textmesh4d.geometry import primitives


def _strip() -> torch.Tensor:
    """A flat strip 2 × 0.2 in the XY plane (longest axis X, thinnest Z)."""
    v, _ = primitives.grid(20, 2, 2.0, 0.2)
    return v.double()


def _distances(p: torch.Tensor) -> torch.Tensor:
    return (p[:, None] - p[None]).norm(dim=-1)


def test_frame_zero_is_rest_for_bend_twist_hop():
    v = _strip()
    for name in ("bend", "twist", "hop"):
        frames = apply_motion(v, name, 6, 0.7)
        assert frames.shape == (6, v.shape[0], 3)
        torch.testing.assert_close(frames[0], v, atol=1e-12, rtol=0)


def test_bend_keeps_neutral_line_length_and_turns_the_end():
    v = _strip()  # extent z = 0, so direction is Z (the strip curls out of its plane)
    amplitude, num_frames = 1.2, 8
    frames = apply_motion(v, "bend", num_frames, amplitude, direction=2)
    neutral = v[:, 1].abs() < 1e-9  # the row y = 0; bending about Y keeps y
    order = torch.argsort(v[neutral, 0])
    rest_line = v[neutral][order]
    rest_seg = (rest_line[1:] - rest_line[:-1]).norm(dim=-1)
    for i in range(num_frames):
        line = frames[i][neutral][order]
        seg = (line[1:] - line[:-1]).norm(dim=-1)
        # chords of a circular arc: each chord = 2R sin(Δφ/2) ≤ arc, equal to rest within 1e-3
        torch.testing.assert_close(seg, rest_seg, atol=2e-3 * float(rest_seg[0]), rtol=0)
        # the anchor (min X) stays, the far end's tangent turns by amplitude·sin(2πt)
        torch.testing.assert_close(line[0], rest_line[0], atol=1e-12, rtol=0)
        tangent = line[-1] - line[-2]
        angle = math.atan2(float(tangent[2]), float(tangent[0]))
        expected = amplitude * math.sin(2 * math.pi * i / num_frames)
        half_segment = expected / (len(seg)) / 2  # the last chord's direction is mid-segment
        assert abs(angle - (expected - half_segment)) < 1e-6  # float32 source positions
        # y (the bend axis) is untouched
        torch.testing.assert_close(frames[i][:, 1], v[:, 1])


def test_twist_rotates_about_axis_linearly():
    v = _strip()
    amplitude, num_frames = 0.9, 4
    frames = apply_motion(v, "twist", num_frames, amplitude)  # axis X, anchor min
    center = (v.min(0).values + v.max(0).values) / 2
    rest_r = (v[:, 1:] - center[1:]).norm(dim=-1)
    s = (v[:, 0] - v[:, 0].min()) / (v[:, 0].max() - v[:, 0].min())
    for i in range(num_frames):
        f = frames[i]
        torch.testing.assert_close(f[:, 0], v[:, 0])  # along the axis: unchanged
        torch.testing.assert_close((f[:, 1:] - center[1:]).norm(dim=-1), rest_r)
        off = rest_r > 1e-9
        a0 = torch.atan2(v[off, 2] - center[2], v[off, 1] - center[1])
        a1 = torch.atan2(f[off, 2] - center[2], f[off, 1] - center[1])
        turn = torch.remainder(a1 - a0 + math.pi, 2 * math.pi) - math.pi
        expected = amplitude * math.sin(2 * math.pi * i / num_frames) * s[off]
        torch.testing.assert_close(turn, expected, atol=1e-9, rtol=0)


def test_wave_travels_along_longest_axis():
    v = _strip()
    amplitude, cycles, num_frames = 0.1, 1.5, 5
    frames = apply_motion(v, "wave", num_frames, amplitude, cycles=cycles)
    u = (v[:, 0] + 1.0) / 2.0
    for i in range(num_frames):
        t = i / num_frames
        expected = amplitude * 2.0 * u * torch.sin(2 * math.pi * (cycles * u - t))
        torch.testing.assert_close(frames[i][:, 2] - v[:, 2], expected)
        torch.testing.assert_close(frames[i][:, :2], v[:, :2])
    # traveling toward +u: with anchor "center" (no envelope) frame 1 is frame 0 shifted by 1/L
    center = apply_motion(v, "wave", num_frames, amplitude, anchor="center", cycles=1.0)
    uc = v[:, 0] / 2.0
    torch.testing.assert_close(
        center[0][:, 2] - v[:, 2], amplitude * 2.0 * torch.sin(2 * math.pi * uc)
    )
    torch.testing.assert_close(
        center[1][:, 2] - v[:, 2],
        amplitude * 2.0 * torch.sin(2 * math.pi * (uc - 1.0 / num_frames)),
    )


def test_hop_is_rigid_with_known_height():
    v, _ = primitives.box((0.4, 0.2, 1.0), segments=2)
    v = v.double()
    amplitude, num_frames = 0.25, 6
    frames = apply_motion(v, "hop", num_frames, amplitude, spin_deg=40.0)
    rest_d = _distances(v)
    size = 1.0
    for i in range(num_frames):
        torch.testing.assert_close(_distances(frames[i]), rest_d, atol=1e-12, rtol=0)
        t = i / num_frames
        rise = float(frames[i][:, 1].mean() - v[:, 1].mean())
        assert abs(rise - amplitude * size * math.sin(math.pi * t)) < 1e-12
    # the turn is about the vertical axis through the center by spin·sin(2πt)
    t = 0.25
    quarter = apply_motion(v, "hop", 4, amplitude, spin_deg=40.0)[1]
    up = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    rot = rotation_about_axis(
        up, torch.tensor(math.radians(40.0) * math.sin(2 * math.pi * t), dtype=torch.float64)
    )
    center = (v.min(0).values + v.max(0).values) / 2
    expected = (v - center) @ rot.T + center + up * amplitude * size * math.sin(math.pi * t)
    torch.testing.assert_close(quarter, expected)


def test_weights_hold_vertices_and_loop_phases_agree():
    v = _strip()
    weights = (v[:, 0] > 0).double()
    for name in MOTIONS:
        frames = apply_motion(v, name, 4, 0.5, weights=weights)
        torch.testing.assert_close(frames[:, weights == 0], v[weights == 0].expand(4, -1, -1))
        # frame i of L frames is frame 2i of 2L frames (same phase i/L)
        double = apply_motion(v, name, 8, 0.5, weights=weights)
        torch.testing.assert_close(double[::2], frames)


def test_keeps_dtype_and_rejects_bad_input():
    v = _strip().float()
    assert apply_motion(v, "bend", 3).dtype == torch.float32
    with pytest.raises(ConfigError):
        apply_motion(v, "spin", 3)
    with pytest.raises(ConfigError):
        apply_motion(v, "bend", 0)
    with pytest.raises(ConfigError):
        apply_motion(v, "bend", 3, axis=0, direction=0)
    with pytest.raises(ConfigError):
        apply_motion(v, "wave", 3, weights=torch.ones(3))
