"""Texture lookups for the rasterizer's fragments: bilinear, or trilinear over a box-filtered mip pyramid.

:func:`texture` samples a texture (Ht,Wt,C) or (B,Ht,Wt,C) at per-fragment texture
coordinates, choosing the mip level from the coordinates' screen derivatives as
nvdiffrast does; :func:`mip_levels` is the flattened pyramid the compiled CPU kernels
(:mod:`.cpu.shading`) read as well, so both paths sample the same texels.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from textmesh4d.errors import RenderError

MAX_MIP_LEVEL = 16
"""Default number of mip levels past the texture itself (:func:`texture`)."""


def _mip_pyramid(tex: Tensor, levels: int) -> list[Tensor]:
    """Box-filtered levels of tex (B,C,H,W): level k is 2^k times smaller (odd sizes round up)."""
    out = [tex]
    for _ in range(levels):
        t = out[-1]
        if t.shape[-1] == 1 and t.shape[-2] == 1:
            break
        out.append(F.avg_pool2d(t, kernel_size=2, stride=2, ceil_mode=True))
    return out


def mip_levels(tex: Tensor, max_mip_level: int) -> tuple[Tensor, Tensor]:
    """The box-filter mip pyramid of tex (B,Ht,Wt,C), flattened: (texels (R,C), levels (L,3)
    long rows (offset, height, width)).

    Level k is 2^k times smaller (odd sizes round up), at most ``max_mip_level`` levels past
    the first (0: the texture alone). Texel (b, y, x) of level k is row
    ``offset_k + (b·height_k + y)·width_k + x``. Differentiable w.r.t. tex.
    """
    bt, ht, wt, c = tex.shape
    n_levels = min(max_mip_level, math.ceil(math.log2(max(ht, wt)))) if max(ht, wt) > 1 else 0
    pyramid = _mip_pyramid(tex.permute(0, 3, 1, 2), max(n_levels, 0))
    flat = torch.cat([lv.permute(0, 2, 3, 1).reshape(-1, c) for lv in pyramid])
    sizes = [(lv.shape[-2], lv.shape[-1]) for lv in pyramid]
    offsets = np.cumsum([0] + [bt * lh * lw for lh, lw in sizes])[:-1]
    levels = torch.tensor([[int(o), lh, lw] for o, (lh, lw) in zip(offsets, sizes, strict=True)])
    return flat, levels


def texture(
    tex: Tensor,
    uv: Tensor,
    view: Tensor | None = None,
    *,
    uv_dc: Tensor | None = None,
    uv_dr: Tensor | None = None,
    wrap: str = "repeat",
    max_mip_level: int = MAX_MIP_LEVEL,
) -> Tensor:
    """Sample texture tex (Ht,Wt,C) or (B,Ht,Wt,C) at texture coordinates uv (N,2).

    ``uv = (0, 0)`` is the bottom-left corner of the image and texture row 0 its top (glTF,
    OBJ): a coordinate samples row ``(1 − v)·Ht``. ``view`` (N,) long picks the texture of
    each sample when tex is batched. Bilinear without ``uv_dc``/``uv_dr``; with the
    screen-space derivatives (N,2) per pixel step right and down, trilinear over a box-filter
    mip pyramid (level from the larger footprint axis, at most ``max_mip_level``), against
    aliasing when a texture is minified. ``wrap``: ``"repeat"`` or ``"clamp"``.
    Differentiable w.r.t. ``tex`` and ``uv``.
    """
    if tex.ndim == 3:
        tex = tex[None]
    if tex.ndim != 4:
        raise RenderError(f"texture must be (Ht,Wt,C) or (B,Ht,Wt,C), got {tuple(tex.shape)}")
    if wrap not in ("repeat", "clamp"):
        raise RenderError(f"unknown texture wrap mode {wrap!r} (repeat or clamp)")
    n = uv.shape[0]
    if view is None or tex.shape[0] == 1:
        view = torch.zeros(n, dtype=torch.long, device=uv.device)
    bt, ht, wt, c = tex.shape
    use_mip = uv_dc is not None and uv_dr is not None
    flat, levels = mip_levels(tex, max_mip_level if use_mip else 0)
    sizes, offsets = levels[:, 1:].to(uv.device), levels[:, 0].to(uv.device)

    def bilinear(level: Tensor) -> Tensor:
        lh, lw = sizes[level, 0], sizes[level, 1]
        x = uv[:, 0] * lw.to(uv.dtype) - 0.5
        y = (1.0 - uv[:, 1]) * lh.to(uv.dtype) - 0.5
        x0, y0 = torch.floor(x.detach()), torch.floor(y.detach())
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        x0, y0 = x0.long(), y0.long()

        def fetch(xi: Tensor, yi: Tensor) -> Tensor:
            if wrap == "repeat":
                xi, yi = torch.remainder(xi, lw), torch.remainder(yi, lh)
            else:
                xi = torch.minimum(xi.clamp_min(0), lw - 1)
                yi = torch.minimum(yi.clamp_min(0), lh - 1)
            return flat[offsets[level] + (view * lh + yi) * lw + xi]

        top = fetch(x0, y0) * (1 - fx) + fetch(x0 + 1, y0) * fx
        bottom = fetch(x0, y0 + 1) * (1 - fx) + fetch(x0 + 1, y0 + 1) * fx
        return top * (1 - fy) + bottom * fy

    if len(levels) == 1:
        return bilinear(torch.zeros(n, dtype=torch.long, device=uv.device))
    scale = torch.tensor([wt, ht], dtype=uv.dtype, device=uv.device)
    footprint = torch.maximum(
        (uv_dc.detach() * scale).norm(dim=-1), (uv_dr.detach() * scale).norm(dim=-1)
    )
    lod = torch.log2(footprint.clamp_min(1e-12)).clamp(0, len(levels) - 1)
    lo = torch.floor(lod).long().clamp_max(len(levels) - 2)
    frac = (lod - lo.to(lod.dtype))[:, None]
    return bilinear(lo) * (1 - frac) + bilinear(lo + 1) * frac
