"""Optional nvdiffrast backend for the renderer facade (CUDA only).

nvdiffrast (NVIDIA, not on PyPI) is used when ``import nvdiffrast.torch`` succeeds and the
tensors live on a CUDA device. Its rasterization is turned into our
:class:`~.rasterizer.Fragments`, so interpolation, texturing and shading are shared with
the PyTorch backend; antialiasing uses nvdiffrast's own ``antialias``.

nvdiffrast's images start at NDC y = −1 (row 0 at the bottom); ours start at the top, so
rows are flipped on the way in and out.
"""

from __future__ import annotations

import importlib
import importlib.util

import torch
from torch import Tensor

from textmesh4d.render.rasterizer import Fragments


def _module():
    return importlib.import_module("nvdiffrast.torch")


def installed() -> bool:
    """Whether ``nvdiffrast.torch`` can be imported."""
    if importlib.util.find_spec("nvdiffrast") is None:
        return False
    try:
        _module()
    except Exception:  # a broken build (missing CUDA toolkit, ...) counts as absent
        return False
    return True


def available(like: Tensor) -> bool:
    """Whether the facade should use nvdiffrast for tensors like ``like``."""
    return like.is_cuda and installed()


def rasterize(pos: Tensor, faces: Tensor, resolution: tuple[int, int]) -> Fragments:
    """Fragments of clip-space positions pos (B,V,4) and faces (F,3), rasterized by nvdiffrast.

    The near and far planes are those of the projection (NDC z in [−1, 1]).
    """
    dr = _module()
    h, w = resolution
    ctx = dr.RasterizeCudaContext(device=pos.device)
    tri = faces.to(device=pos.device, dtype=torch.int32).contiguous()
    rast, rast_db = dr.rasterize(ctx, pos.float().contiguous(), tri, (h, w), grad_db=True)
    rast, rast_db = rast.flip(1), rast_db.flip(1)  # row 0 at the top
    flat = rast.reshape(-1, 4)
    pixel = (flat[:, 3] > 0).nonzero().squeeze(1)
    face = flat[pixel, 3].long() - 1
    u, v = flat[pixel, 0], flat[pixel, 1]
    bary = torch.stack([u, v, 1.0 - u - v], -1).to(pos.dtype)
    db = rast_db.reshape(-1, 4)[pixel].detach().to(pos.dtype)  # du/dX, du/dY, dv/dX, dv/dY (Y up)
    bary_dc = torch.stack([db[:, 0], db[:, 2], -db[:, 0] - db[:, 2]], -1)
    bary_dr = -torch.stack([db[:, 1], db[:, 3], -db[:, 1] - db[:, 3]], -1)  # rows grow downward
    b = pos.shape[0]
    view = torch.div(pixel, h * w, rounding_mode="floor")
    corner_w = pos[..., 3][view[:, None], faces.long()[face]]
    view_depth = (bary * corner_w).sum(-1)
    frags = Fragments(pixel, face, bary, bary_dc, bary_dr, view_depth, b, (h, w))
    frags.backend_data = rast  # nvdiffrast's own output, for its antialias
    return frags


def antialias(color: Tensor, frags: Fragments, pos: Tensor, faces: Tensor) -> Tensor:
    """nvdiffrast's analytic antialiasing of color (B,H,W,C) (rows from the top)."""
    dr = _module()
    rast = frags.backend_data.flip(1)
    tri = faces.to(device=pos.device, dtype=torch.int32).contiguous()
    out = dr.antialias(color.flip(1).float().contiguous(), rast, pos.float().contiguous(), tri)
    return out.flip(1).to(color.dtype)
