"""Gradient-noise fields for the reference guidance: per pixel, or shaped like score distillation's.

Every kind gives, for images ``(..., H, W, 3)``, a zero-mean Gaussian field whose
standard deviation is exactly 1 at every pixel and channel, so that a scale σ means the
same thing for every kind; they differ in spatial correlation:

- ``pixel``: independent per pixel and channel (``N(0,1)``).
- ``latent``: the structure of score distillation's gradient, which is produced in a
  latent space of one cell per 8×8 pixels and decoded to RGB: per image, 4 channels of
  iid ``N(0,1)`` on a grid of ``ceil(H/8)×ceil(W/8)`` cells, mapped to RGB by a fixed
  random 1×1 mixing ``A`` (3×4) and upsampled bilinearly (``align_corners=False``) to H×W.
- ``low-frequency``: the same on a grid of ``ceil(H/32)×ceil(W/32)`` cells (cells of 32
  pixels, four times the latent's correlation length): motion-scale disturbances.

**Exact per-pixel scaling.** Bilinear upsampling is linear and separable: output pixel
(y, x) is ``Σ_{a,b} r_ya c_xb z_ab`` with the 1-D interpolation weights r (H×h) and c
(W×w) (read off by upsampling the identity), and after the mixing channel ``o`` of a
cell is ``Σ_j A_oj z_j`` with variance ``‖A_o‖²``. The cells being independent, the
variance at (y, x, o) is ``‖A_o‖² · (Σ_a r_ya²) · (Σ_b c_xb²)``. The field is divided by
the square root of that analytic map, so its variance is 1 at every pixel and channel —
exactly, not only on average over the image. (Bilinear weights are largest near cell
centres, so the raw variance varies across a cell between about 1/4 and 1.)

Draws are independent for every image (view and frame) and every call (step); the mixing
is drawn once from its own seed.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from textmesh4d.errors import ConfigError

NoiseKind = Literal["pixel", "latent", "low-frequency"]
"""Names of the gradient-noise kinds."""
NOISE_KINDS: tuple[str, ...] = ("pixel", "latent", "low-frequency")
"""The kinds, in the order of the module docstring."""
CELL_SIZE = {"latent": 8, "low-frequency": 32}
"""Pixels per grid cell of the correlated kinds (the grid is ``ceil(H / size)`` cells high)."""
LATENT_CHANNELS = 4
"""Channels of the latent grid before the 1×1 mixing to RGB."""


def mixing_matrix(seed: int, dtype: torch.dtype = torch.float32) -> Tensor:
    """The fixed random 1×1 mixing (3, LATENT_CHANNELS), ``N(0,1)`` entries from ``seed`` (CPU)."""
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(3, LATENT_CHANNELS, generator=gen, dtype=torch.float64).to(dtype)


def _interpolation_weights(cells: int, size: int, dtype: torch.dtype, device) -> Tensor:
    """(size, cells) weights of 1-D linear upsampling from ``cells`` to ``size`` samples."""
    eye = torch.eye(cells, dtype=dtype, device=device)[:, None, :]  # (cells, 1, cells)
    up = F.interpolate(eye, size=size, mode="linear", align_corners=False)  # (cells, 1, size)
    return up[:, 0, :].T


def correlated_noise(
    shape: tuple[int, ...],
    cell: int,
    mixing: Tensor,
    generator: torch.Generator,
    *,
    dtype: torch.dtype,
    device: torch.device,
) -> Tensor:
    """Unit-variance noise ``shape = (..., H, W, 3)`` correlated over cells of ``cell`` pixels.

    ``mixing: (3, C)``; the grid is ``ceil(H/cell) × ceil(W/cell)`` with C channels, drawn
    from ``generator`` (on ``device``), mixed, upsampled bilinearly and divided by the
    analytic std map (module docstring).
    """
    *lead, h, w, c = shape
    if c != 3:
        raise ConfigError(f"correlated noise is for RGB images (...,H,W,3), got {tuple(shape)}")
    gh, gw = max(1, math.ceil(h / cell)), max(1, math.ceil(w / cell))
    n = math.prod(lead)
    mix = mixing.to(device=device, dtype=dtype)
    z = torch.randn((n, mix.shape[1], gh, gw), generator=generator, device=device, dtype=dtype)
    rgb = torch.einsum("oc,ncyx->noyx", mix, z)
    up = F.interpolate(rgb, size=(h, w), mode="bilinear", align_corners=False)
    rows = (_interpolation_weights(gh, h, dtype, device) ** 2).sum(1)  # (H,)
    cols = (_interpolation_weights(gw, w, dtype, device) ** 2).sum(1)  # (W,)
    std = ((mix**2).sum(1)[:, None, None] * rows[:, None] * cols[None, :]).sqrt()  # (3,H,W)
    return (up / std).permute(0, 2, 3, 1).reshape(shape)


def gradient_noise(
    shape: tuple[int, ...],
    kind: str,
    generator: torch.Generator,
    mixing: Tensor | None = None,
    *,
    dtype: torch.dtype,
    device: torch.device,
) -> Tensor:
    """Zero-mean noise of unit per-element std, ``shape = (..., H, W, 3)``, of ``kind``.

    ``pixel`` is ``torch.randn(shape)`` (any shape); the correlated kinds need ``mixing``
    (:func:`mixing_matrix`).
    """
    if kind == "pixel":
        return torch.randn(shape, generator=generator, device=device, dtype=dtype)
    if kind not in CELL_SIZE:
        raise ConfigError(f"unknown noise kind {kind!r} (known: {', '.join(NOISE_KINDS)})")
    if mixing is None:
        raise ConfigError(f"noise kind {kind!r} needs a mixing matrix")
    return correlated_noise(shape, CELL_SIZE[kind], mixing, generator, dtype=dtype, device=device)
