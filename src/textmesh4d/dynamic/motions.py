"""Procedural motions that animate any mesh: ground truth for fitting and benchmarks.

Every motion maps rest vertices (V,3) to frames (L,V,3). Frame i sits at phase
``t = i / L`` of one loop, so frame L would equal frame 0 and the sequence repeats
without a jump. The axes come from the mesh's bounding box unless given:

- ``axis``: the axis the motion runs along (default: the longest side);
- ``direction``: the axis displacements point along for ``bend`` and ``wave``
  (default: the shortest of the other two sides — a flag's normal);
- ``anchor``: the end of ``axis`` that stays put, ``"min"``, ``"max"`` or ``"center"``.

Motions (``amplitude`` is unit-free):

- ``bend``: the mesh curls about a line through the anchor, parallel to the third axis,
  like a strip wrapped onto a circle; the far end turns by ``amplitude·sin(2πt)`` radians.
  Lengths along ``axis`` are kept on the neutral line (``direction`` coordinate 0).
- ``twist``: rotation about ``axis`` (through the bounding-box center) by an angle growing
  linearly from the anchor to ``amplitude·sin(2πt)`` radians at the far end.
- ``wave``: a traveling wave along ``axis``: displacement along ``direction`` of
  ``amplitude·size·w(s)·sin(2π(cycles·s − t))``, ``s ∈ [0,1]`` the distance from the
  anchor over the length and ``w(s) = s`` (held at the anchor) or 1 for anchor ``center``.
- ``hop``: rigid: a jump of height ``amplitude·size·sin(πt)`` along +Y with a turn about
  the vertical axis through the center of ``spin_deg·sin(2πt)`` degrees.

``size`` is the longest bounding-box side. ``weights`` (V,) in [0, 1] scale each vertex's
displacement (0 keeps a vertex at rest, e.g. a flag's pole).
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import torch
from torch import Tensor

from textmesh4d.errors import ConfigError

MotionName = Literal["bend", "twist", "wave", "hop"]
"""The procedural motions :func:`apply_motion` knows."""
MOTIONS: tuple[str, ...] = get_args(MotionName)
"""Names of the procedural motions, in documentation order."""

Anchor = Literal["min", "max", "center"]


def rotation_about_axis(axis: Tensor, angle: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) by ``angle`` (...,) radians about unit ``axis`` (3,) (Rodrigues)."""
    axis = axis / axis.norm()
    k = torch.zeros(3, 3, dtype=angle.dtype, device=angle.device)
    x, y, z = axis.to(angle).unbind()
    k[0, 1], k[0, 2], k[1, 0], k[1, 2], k[2, 0], k[2, 1] = -z, y, z, -x, -y, x
    eye = torch.eye(3, dtype=angle.dtype, device=angle.device)
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    return eye + s * k + (1.0 - c) * (k @ k)


def rotate_about_line(points: Tensor, origin: Tensor, axis: Tensor, angle: Tensor) -> Tensor:
    """Points (N,3) rotated about the line ``origin + λ·axis`` by each ``angle`` (L,): (L,N,3)."""
    rot = rotation_about_axis(axis.to(points), angle.to(points))  # (L,3,3)
    return (points - origin) @ rot.transpose(-1, -2) + origin


def loop_phases(num_frames: int, dtype=torch.float64, device=None) -> Tensor:
    """Phases t_i = i / L, (L,), of a looping sequence of ``num_frames`` frames."""
    return torch.arange(num_frames, dtype=dtype, device=device) / num_frames


def apply_motion(
    vertices: Tensor,
    name: str,
    num_frames: int,
    amplitude: float = 0.5,
    *,
    axis: int | None = None,
    direction: int | None = None,
    anchor: Anchor = "min",
    cycles: float = 1.0,
    spin_deg: float = 30.0,
    weights: Tensor | None = None,
) -> Tensor:
    """Animate rest ``vertices`` (V,3) with motion ``name``: frames (L,V,3), same dtype.

    See the module docstring for the motions and their parameters. Raises ConfigError on
    an unknown motion, axis or anchor, or ``num_frames < 1``.
    """
    if name not in MOTIONS:
        raise ConfigError(f"unknown motion {name!r} (known: {', '.join(MOTIONS)})")
    if num_frames < 1:
        raise ConfigError(f"num_frames must be >= 1, got {num_frames}")
    if anchor not in get_args(Anchor):
        raise ConfigError(f"unknown anchor {anchor!r} (min, max or center)")
    if vertices.ndim != 2 or vertices.shape[-1] != 3:
        raise ConfigError(f"vertices must be (V,3), got {tuple(vertices.shape)}")
    v = vertices.to(torch.float64)
    lo, hi = v.min(0).values, v.max(0).values
    extent = hi - lo
    size = float(extent.max().clamp_min(1e-12))
    a = int(extent.argmax()) if axis is None else int(axis)
    if a not in (0, 1, 2):
        raise ConfigError(f"axis must be 0, 1 or 2, got {a}")
    others = [i for i in range(3) if i != a]
    b = min(others, key=lambda i: float(extent[i])) if direction is None else int(direction)
    if b == a or b not in (0, 1, 2):
        raise ConfigError(f"direction must be an axis other than {a}, got {b}")
    length = float(extent[a].clamp_min(1e-12))
    origin = {"min": lo[a], "max": hi[a], "center": (lo[a] + hi[a]) / 2}[anchor]
    # signed distance from the anchor, pointing into the mesh
    sign = -1.0 if anchor == "max" else 1.0
    s = sign * (v[:, a] - origin)  # (V,) in [0, length] (or ±length/2 for center)
    t = loop_phases(num_frames, device=v.device)  # (L,)
    center = (lo + hi) / 2

    if name == "bend":
        # the far end turns by phi_end; curvature kappa = phi_end / length on the neutral line
        kappa = (amplitude * torch.sin(2 * math.pi * t) / length)[:, None]  # (L,1)
        phi = kappa * s  # (L,V)
        h = v[:, b] - center[b]
        # sin(phi)/kappa = s·sinc and (1-cos phi)/kappa = s·(1-cos phi)/phi stay finite at kappa = 0
        along = s * torch.sinc(phi / math.pi) - h * torch.sin(phi)
        across = s * _one_minus_cos_over(phi) + h * torch.cos(phi)
        out = v.expand(num_frames, -1, -1).clone()
        out[..., a] = origin + sign * along
        out[..., b] = center[b] + across
    elif name == "twist":
        angle = amplitude * torch.sin(2 * math.pi * t)[:, None] * (s / length)  # (L,V)
        c, d = others
        p, q = v[:, c] - center[c], v[:, d] - center[d]
        cos, sin = torch.cos(angle), torch.sin(angle)
        out = v.expand(num_frames, -1, -1).clone()
        out[..., c] = center[c] + cos * p - sin * q
        out[..., d] = center[d] + sin * p + cos * q
    elif name == "wave":
        u = s / length
        envelope = torch.ones_like(u) if anchor == "center" else u
        disp = amplitude * size * envelope * torch.sin(2 * math.pi * (cycles * u - t[:, None]))
        out = v.expand(num_frames, -1, -1).clone()
        out[..., b] = v[:, b] + disp
    else:  # hop
        up = torch.tensor([0.0, 1.0, 0.0], dtype=v.dtype, device=v.device)
        angle = torch.deg2rad(torch.as_tensor(spin_deg, dtype=v.dtype)) * torch.sin(2 * math.pi * t)
        out = rotate_about_line(v, center, up, angle)
        out[..., 1] += amplitude * size * torch.sin(math.pi * t)[:, None]

    if weights is not None:
        w = weights.to(v).reshape(1, -1, 1)
        if w.shape[1] != v.shape[0]:
            raise ConfigError(
                f"weights must be (V,) with V={v.shape[0]}, got {tuple(weights.shape)}"
            )
        out = v + w * (out - v)
    return out.to(vertices.dtype)


def _one_minus_cos_over(phi: Tensor) -> Tensor:
    """(1 − cos φ)/φ, continuous at φ = 0 (= 2 sin²(φ/2)/φ = sin(φ/2)·sinc(φ/2π))."""
    return torch.sin(phi / 2) * torch.sinc(phi / (2 * math.pi))
