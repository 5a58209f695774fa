"""UV atlas (xatlas) and baking a color field into a texture image.

Baking rasterizes every triangle in UV space (pure PyTorch): each texel center inside a
triangle gets the color field at the matching surface point. Texels just outside an
island (within ``seam_margin`` texels) take the color at the nearest point of the nearest
triangle, so bilinear lookups at an island's border read surface colors, not background;
the texels beyond are filled by dilation, ``padding`` texels wide, so that mip-mapping
and filtering in a viewer do not bleed the empty atlas into the seams.

Texture convention (as :class:`~textmesh4d.geometry.mesh.Mesh`): uv (0,0) is the
bottom-left corner of the image, row 0 is the top row; texel (row r, column c) has its
center at ``u = (c + 0.5)/W``, ``v = 1 − (r + 0.5)/H``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from textmesh4d.config import param
from textmesh4d.errors import MeshError


@dataclass
class TextureConfig:
    """The UV atlas and the baked texture."""

    resolution: int = param(1024, ge=16, le=8192)
    """Texture width and height in texels."""
    padding: int = param(4, ge=0, le=64)
    """Texels between charts in the atlas, and the width of the dilation around each island."""
    seam_margin: float = param(1.5, ge=0.0, le=8.0)
    """Texels outside an island closer than this (in texels) get the color of the nearest surface point."""
    chunk: int = param(262144, ge=1)
    """Texel candidates (or color-field points) processed at once."""


def uv_atlas(
    vertices: Tensor, faces: Tensor, config: TextureConfig | None = None
) -> tuple[Tensor, Tensor]:
    """A UV atlas of the mesh: uvs (T,2) in [0,1] and per-corner indices uv_faces (F,3).

    Faces keep their order; ``uv_faces[f]`` are the UV corners of ``faces[f]``.
    """
    import xatlas

    cfg = config or TextureConfig()
    v = vertices.detach().double().cpu().numpy().astype(np.float32)
    f = faces.detach().cpu().numpy().astype(np.uint32)
    atlas = xatlas.Atlas()
    atlas.add_mesh(v, f)
    pack = xatlas.PackOptions()
    pack.resolution = cfg.resolution
    pack.padding = cfg.padding
    pack.bilinear = True
    atlas.generate(xatlas.ChartOptions(), pack)
    if atlas.atlas_count != 1:
        raise MeshError(
            f"the UV atlas needs {atlas.atlas_count} pages at {cfg.resolution}²; raise texture.resolution"
        )
    vmapping, indices, uvs = atlas[0]
    if indices.shape != f.shape or not np.array_equal(vmapping[indices], f):
        raise MeshError(
            "the UV atlas does not match the mesh's faces (degenerate or non-manifold input)"
        )
    return (
        torch.from_numpy(np.ascontiguousarray(uvs, dtype=np.float32)).to(vertices.device),
        torch.from_numpy(indices.astype(np.int64)).to(vertices.device),
    )


def _nearest_on_triangles(p: Tensor, a: Tensor, b: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
    """Barycentrics (N,3) of the point of triangle abc nearest to p, and the distance (N,); 2-D inputs (N,2)."""
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(-1), (v0 * v1).sum(-1), (v1 * v1).sum(-1)
    d20, d21 = (v2 * v0).sum(-1), (v2 * v1).sum(-1)
    denom = (d00 * d11 - d01 * d01).clamp_min(1e-20)
    w1 = (d11 * d20 - d01 * d21) / denom
    w2 = (d00 * d21 - d01 * d20) / denom
    bary = torch.stack([1 - w1 - w2, w1, w2], -1)
    inside = (bary >= 0).all(-1)
    # outside: the nearest point lies on one of the three edges
    best_d = torch.full_like(w1, float("inf"))
    best_b = bary.clone()
    corners = (a, b, c)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        e = corners[j] - corners[i]
        s = (((p - corners[i]) * e).sum(-1) / (e * e).sum(-1).clamp_min(1e-20)).clamp(0, 1)
        q = corners[i] + s[:, None] * e
        d = (p - q).norm(dim=-1)
        eb = torch.zeros_like(bary)
        eb[:, i] = 1 - s
        eb[:, j] = s
        closer = d < best_d
        best_d = torch.where(closer, d, best_d)
        best_b = torch.where(closer[:, None], eb, best_b)
    dist = torch.where(inside, torch.zeros_like(best_d), best_d)
    return torch.where(inside[:, None], bary, best_b), dist


def rasterize_uv(
    uvs: Tensor, uv_faces: Tensor, resolution: int, margin: float, chunk: int = 262144
) -> tuple[Tensor, Tensor, Tensor]:
    """For every texel: the nearest face (H·W,) long (−1: none within ``margin``), barycentrics (H·W,3), distance (H·W,).

    Distances are in texels; 0 means the texel center lies inside the face.
    """
    res = resolution
    dev = uvs.device
    px = torch.stack(
        [uvs[:, 0] * res, (1.0 - uvs[:, 1]) * res], -1
    ).double()  # (T,2), x right, y down
    tri = px[uv_faces]  # (F,3,2)
    lo = (tri.min(1).values - 0.5 - margin).floor().clamp(0, res - 1).long()
    hi = (tri.max(1).values - 0.5 + margin).ceil().clamp(0, res - 1).long()
    size = (hi - lo + 1).clamp_min(0)
    counts = size[:, 0] * size[:, 1]
    best_dist = torch.full((res * res,), float("inf"), dtype=torch.float64, device=dev)
    best_face = torch.full((res * res,), -1, dtype=torch.long, device=dev)
    best_bary = torch.zeros(res * res, 3, dtype=torch.float64, device=dev)
    face_ids = torch.arange(len(uv_faces), device=dev)
    start = 0
    while start < len(uv_faces):
        # a run of faces whose candidate texels fit in one chunk
        cum = counts[start:].cumsum(0)
        stop = start + max(1, int((cum <= chunk).sum()))
        fid = face_ids[start:stop].repeat_interleave(counts[start:stop])
        local = torch.arange(len(fid), device=dev) - (
            cum[: stop - start] - counts[start:stop]
        ).repeat_interleave(counts[start:stop])
        w = size[fid, 0]
        col = lo[fid, 0] + local % w
        row = lo[fid, 1] + local // w
        centers = torch.stack([col + 0.5, row + 0.5], -1).double()
        t = tri[fid]
        bary, dist = _nearest_on_triangles(centers, t[:, 0], t[:, 1], t[:, 2])
        keep = dist <= margin
        texel = (row * res + col)[keep]
        dist, bary, fid = dist[keep], bary[keep], fid[keep]
        # per texel keep the nearest candidate; ties go to the lowest face id (earlier chunks win)
        merged = best_dist.scatter_reduce(0, texel, dist, reduce="amin")
        winner = (dist == merged[texel]) & (dist < best_dist[texel])
        lowest = torch.full_like(best_face, len(uv_faces)).scatter_reduce(
            0, texel[winner], fid[winner], reduce="amin"
        )
        chosen = winner & (fid == lowest[texel])
        best_face[texel[chosen]] = fid[chosen]
        best_bary[texel[chosen]] = bary[chosen]
        best_dist = merged
        start = stop
    return best_face, best_bary, best_dist


def dilate(texture: Tensor, mask: Tensor, iterations: int) -> tuple[Tensor, Tensor]:
    """Grow the filled region ``mask`` (H,W) bool of ``texture`` (H,W,C) by ``iterations`` texels.

    Each new texel is the mean of its filled 8-neighbours.
    """
    img = (texture * mask[..., None]).permute(2, 0, 1)[None]
    m = mask[None, None].to(texture.dtype)
    kernel = torch.ones(1, 1, 3, 3, dtype=texture.dtype, device=texture.device)
    for _ in range(iterations):
        n = F.conv2d(m, kernel, padding=1)
        s = F.conv2d(img, kernel.expand(img.shape[1], 1, 3, 3), padding=1, groups=img.shape[1])
        grow = (n > 0) & (m == 0)
        img = torch.where(grow, s / n.clamp_min(1), img)
        m = torch.where(grow, torch.ones_like(m), m)
    return img[0].permute(1, 2, 0), m[0, 0] > 0


@torch.no_grad()
def bake_texture(
    vertices: Tensor,
    faces: Tensor,
    uvs: Tensor,
    uv_faces: Tensor,
    color: Callable[[Tensor], Tensor],
    config: TextureConfig | None = None,
) -> tuple[Tensor, Tensor]:
    """Bake ``color`` ((N,3) points → (N,3) RGB in [0,1]) into a texture over the atlas.

    Returns the texture (H,W,3) float32 and the mask (H,W) bool of texels on or within
    ``seam_margin`` of an island (before dilation). Texels neither covered nor reached by
    dilation get the mean color of the covered ones.
    """
    cfg = config or TextureConfig()
    res = cfg.resolution
    face, bary, _ = rasterize_uv(uvs, uv_faces, res, cfg.seam_margin, cfg.chunk)
    covered = face >= 0
    idx = covered.nonzero()[:, 0]
    corners = vertices.double()[faces[face[idx]]]  # (N,3,3)
    points = (bary[idx, :, None] * corners).sum(1).to(vertices.dtype)
    texture = torch.zeros(res * res, 3, dtype=torch.float32, device=vertices.device)
    if len(idx):
        rgb = torch.cat([color(p).float() for p in points.split(cfg.chunk)])
        texture[idx] = rgb.clamp(0, 1)
    texture = texture.reshape(res, res, 3)
    mask = covered.reshape(res, res)
    filled, reached = dilate(texture, mask, cfg.padding)
    if len(idx):
        filled = torch.where(reached[..., None], filled, texture[mask].mean(0))
    return filled, mask


def sample_texture(texture: Tensor, uv: Tensor) -> Tensor:
    """Bilinear lookup (N,3) of ``texture`` (H,W,3) at uv (N,2), in the convention above."""
    grid = torch.stack([uv[:, 0] * 2 - 1, 1 - uv[:, 1] * 2], -1).to(texture)  # grid_sample: y down
    img = texture.permute(2, 0, 1)[None]
    out = F.grid_sample(
        img, grid[None, None], mode="bilinear", padding_mode="border", align_corners=False
    )
    return out[0, :, 0].T
