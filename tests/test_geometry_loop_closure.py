"""Loop-closure figures on analytic motions: a uniform rotation loops, a ramp jumps back."""

from __future__ import annotations

import math

import pytest
import torch

from textmesh4d.errors import MeshError
from textmesh4d.geometry.metrics import loop_closure


def _turning(length: int, turns: float = 1.0) -> torch.Tensor:
    """Points on circles of radius 1..V turned uniformly, ``turns`` full turns over L frames."""
    radius = torch.arange(1, 6, dtype=torch.float64)
    angle = 2 * math.pi * turns * torch.arange(length, dtype=torch.float64) / length
    x = radius[None] * torch.cos(angle)[:, None]
    y = radius[None] * torch.sin(angle)[:, None]
    return torch.stack([x, y, torch.zeros_like(x)], -1)


def test_a_uniform_rotation_loops_without_a_seam():
    length = 16
    out = loop_closure(_turning(length))
    # every step is a chord 2r·sin(π/L), every velocity change 4r·sin²(π/L): mean r = 3
    chord = 2 * 3 * math.sin(math.pi / length)
    assert out["wrap_displacement"] == pytest.approx(chord, rel=1e-12)
    assert out["median_displacement"] == pytest.approx(chord, rel=1e-12)
    change = 4 * 3 * math.sin(math.pi / length) ** 2
    assert out["median_velocity_change"] == pytest.approx(change, rel=1e-9)
    assert out["displacement_ratio"] == pytest.approx(1.0, rel=1e-12)
    assert out["velocity_ratio"] == pytest.approx(1.0, rel=1e-9)


def test_a_ramp_jumps_back_at_the_wrap():
    length = 10
    c = torch.tensor([0.3, -0.4, 0.0], dtype=torch.float64)  # |c| = 0.5
    frames = torch.arange(length, dtype=torch.float64)[:, None, None] * c + torch.randn(
        1, 7, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)
    )
    out = loop_closure(frames)
    assert out["median_displacement"] == pytest.approx(0.5, rel=1e-12)
    assert out["wrap_displacement"] == pytest.approx(0.5 * (length - 1), rel=1e-12)
    assert out["displacement_ratio"] == pytest.approx(length - 1, rel=1e-12)
    # constant velocity: no change inside; at the seam −(L−1)c against c, both sides: L|c|
    assert out["median_velocity_change"] == pytest.approx(0.0, abs=1e-12)
    assert out["wrap_velocity_change"] == pytest.approx(0.5 * length, rel=1e-12)
    assert out["velocity_ratio"] is None


def test_half_a_turn_does_not_close():
    out = loop_closure(_turning(12, turns=0.5))
    # steps of π/12 are chords 2r·sin(π/24); the wrap back from 11π/12 is 2r·sin(11π/24)
    ratio = math.sin(11 * math.pi / 24) / math.sin(math.pi / 24)
    assert out["displacement_ratio"] == pytest.approx(ratio, rel=1e-9)


def test_too_few_frames_is_an_error():
    with pytest.raises(MeshError):
        loop_closure(torch.zeros(2, 4, 3))
