"""Differentiable triangle rasterization in PyTorch (nvdiffrast-style primitives).

On float32/float64 CPU tensors the hot steps (visibility, barycentrics, interpolation, the
silhouette search and blend of antialiasing, edge topology) run as compiled kernels from
:mod:`.cpu` when numba imports (``backend="auto"``/``"numba"``); the PyTorch code
here is the reference they match and the path for every other device (``"torch"``).

Four pure functions, batched over B views, two of them here:

- :func:`rasterize` — clip-space positions (B,V,4) and faces (F,3) → :class:`Fragments`:
  per-pixel face id, perspective-correct barycentrics and view depth.
- :func:`interpolate` — vertex or face-varying attributes at the pixels.
- :func:`.texture_sampling.texture` — bilinear or trilinear (mip-mapped) texture lookup.
- :func:`.antialias.antialias` — analytic blending across silhouette edges, which makes
  images differentiable w.r.t. the positions of silhouette vertices.

How :func:`rasterize` works (no Python loop over faces or pixels):

1. Every face gets three homogeneous edge functions in pixel space,
   ``D_i(p) = (h_j × h_k) · (x, y, 1)`` with ``h = (X, Y, w)`` the vertex in homogeneous
   pixel coordinates (X/w the column, Y/w the row) and (x, y) a pixel center. ``D_i / det``
   (``det = h_0 · (h_1 × h_2)``) are the screen-space barycentrics divided by the view
   depth (Olano & Greer, homogeneous rasterization), so a pixel is covered iff all
   ``sign(det)·D_i ≥ 0``, and ``ΣD_i / det`` is its inverse view depth. No clipping is
   needed: points behind the eye get a negative depth and the near plane is a depth test.
   A shared edge gives bit-for-bit opposite ``D`` in its two faces, so meshes are watertight.
2. Faces are binned by their pixel bounding boxes into blocks of a few sizes per axis
   (1, 2, 3, 4, 6, 8, 12, 16 pixels; bigger boxes are split into several blocks). Each
   block size is one batched, separable evaluation of the edge functions on a
   (faces × block pixels) grid, in chunks bounded by ``chunk_elements``.
3. The z-buffer is one ``scatter_reduce(amax)`` of int64 keys
   ``inverse_depth_bits << 32 | (2³² − 1 − face)``: positive float32 bit patterns order
   like the floats, and ties go to the lower face index.
4. For the winning face of each covered pixel the barycentrics are recomputed with
   autograd on (in pixel-centered coordinates, accurate in float32), so gradients reach
   the vertex positions at interior pixels; silhouettes get theirs from :func:`antialias`.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch
from torch import Tensor

from textmesh4d.errors import RenderError

if TYPE_CHECKING:
    from textmesh4d.render.camera import Cameras

_LOW32 = 0xFFFFFFFF

Backend = Literal["auto", "torch", "numba"]
BACKENDS: tuple[str, ...] = ("auto", "torch", "numba")


@dataclass
class Fragments:
    """What :func:`rasterize` found: the visible face at every pixel, stored compactly.

    Only covered pixels are stored (N of them); the dense views (``face_id``, ``bary``,
    ``depth``) scatter them into (B,H,W,...) images.
    """

    pixel: Tensor
    """(N,) long flat index ``b·H·W + r·W + c`` of each covered pixel."""
    face: Tensor
    """(N,) long index of the visible face (into ``faces``) at each covered pixel."""
    bary: Tensor
    """(N,3) perspective-correct barycentrics; differentiable w.r.t. the clip positions."""
    bary_dc: Tensor | None
    """(N,3) derivative of ``bary`` per pixel step to the right (for mip-mapping), if asked for."""
    bary_dr: Tensor | None
    """(N,3) derivative of ``bary`` per pixel step down, if asked for."""
    view_depth: Tensor
    """(N,) view depth (clip w) of the surface point at each covered pixel."""
    batch: int
    """Number of views B."""
    resolution: tuple[int, int]
    """Image size (H, W)."""
    backend_data: Tensor | None = None
    """A backend's own dense rasterization output when another backend made the fragments."""

    @property
    def view(self) -> Tensor:
        """(N,) long view index of each covered pixel."""
        h, w = self.resolution
        return torch.div(self.pixel, h * w, rounding_mode="floor")

    def scatter(self, values: Tensor, fill: float = 0.0) -> Tensor:
        """Dense (B,H,W,C) image of per-fragment ``values`` (N,C), ``fill`` elsewhere."""
        h, w = self.resolution
        out = values.new_full((self.batch * h * w, values.shape[-1]), fill)
        out = out.index_put((self.pixel,), values)
        return out.reshape(self.batch, h, w, values.shape[-1])

    @property
    def face_id(self) -> Tensor:
        """(B,H,W) long visible face per pixel, −1 where nothing is drawn."""
        h, w = self.resolution
        out = torch.full((self.batch * h * w,), -1, dtype=torch.long, device=self.pixel.device)
        out[self.pixel] = self.face
        return out.reshape(self.batch, h, w)

    @property
    def mask(self) -> Tensor:
        """(B,H,W,1) float coverage without antialiasing (1 where a face is drawn)."""
        return self.scatter(torch.ones_like(self.view_depth)[:, None])

    @property
    def depth(self) -> Tensor:
        """(B,H,W,1) view depth, 0 in the background."""
        return self.scatter(self.view_depth[:, None])


def _clip_to_pixels(resolution: tuple[int, int], like: Tensor) -> Tensor:
    """(4,3) M with [x, y, z, w]·M = (X, Y, w): X = (x + w)·W/2, Y = (w − y)·H/2."""
    h, w = resolution
    m = like.new_zeros((4, 3))
    m[0, 0], m[3, 0] = w / 2.0, w / 2.0
    m[1, 1], m[3, 1] = -h / 2.0, h / 2.0
    m[3, 2] = 1.0
    return m


def homogeneous_pixels(pos: Tensor, resolution: tuple[int, int]) -> Tensor:
    """(B,V,3) homogeneous pixel coordinates (X, Y, w): X/w is the column, Y/w the row."""
    # one (4,3) product. Selecting and stacking the channels instead costs twice as much with
    # its backward (a zero-filled (B,V,4) gradient per select)
    return pos @ _clip_to_pixels(resolution, pos)


def pixel_transform(cameras: Cameras) -> Tensor:
    """(B,4,3) world → homogeneous pixel coordinates: ``[x, y, z, 1]·M[b]`` is
    :func:`homogeneous_pixels` of the point's clip-space position in view b (the same up to
    rounding; differentiable w.r.t. the cameras)."""
    clip = cameras.full_projection().transpose(1, 2)
    return clip @ _clip_to_pixels(cameras.resolution, clip)


def _edge_values(hv: Tensor, pc: Tensor, pr: Tensor) -> Tensor:
    """Homogeneous edge functions D (…,3) of triangles hv (…,3,3) at pixel points (pc, pr) (…).

    Computed in coordinates shifted to the pixel (X − pc·w, Y − pr·w), which keeps the
    products small (accurate in float32), and as ``X'_j·Y'_k − Y'_j·X'_k``, which is exactly
    negated when an edge is walked the other way (watertight shared edges).
    """
    cw = hv[..., 2]
    x0, x1, x2 = (hv[..., 0] - pc[..., None] * cw).unbind(-1)
    y0, y1, y2 = (hv[..., 1] - pr[..., None] * cw).unbind(-1)
    return torch.stack([x1 * y2 - y1 * x2, x2 * y0 - y2 * x0, x0 * y1 - y0 * x1], -1)


def cross2(a: Tensor, b: Tensor) -> Tensor:
    """2D cross product ``a_x·b_y − a_y·b_x`` (…,) of a, b (…,2)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _block_sizes(max_block: int) -> list[int]:
    """Block side lengths: powers of two and 1.5× them, up to ``max_block`` (little wasted work)."""
    sizes = {1, max_block}
    k = 2
    while k <= max_block:
        sizes.update({k, k * 3 // 2} if k * 3 // 2 <= max_block else {k})
        k *= 2
    return sorted(sizes)


def _bin_faces(
    comps: Tensor, resolution: tuple[int, int], near: float, far: float
) -> tuple[Tensor, Tensor]:
    """Inclusive pixel bounding boxes (G',4) as (c0, r0, c1, r1) and indices (G',) of the faces
    that may cover a pixel center.

    comps: (9,G) rows X0, X1, X2, Y0, Y1, Y2, w0, w1, w2 of the faces' homogeneous pixel
    coordinates (contiguous rows: every step is a flat elementwise op). A face with all
    vertices in front of the eye gets its projected box; one that straddles the eye plane but
    reaches past the near plane covers the whole screen (its pixels are still clipped
    exactly); faces entirely nearer than ``near`` or farther than ``far`` are dropped.
    """
    h, w = resolution
    xs, ys, ws = comps[0:3], comps[3:6], comps[6:9]
    w_min = torch.minimum(torch.minimum(ws[0], ws[1]), ws[2])
    w_max = torch.maximum(torch.maximum(ws[0], ws[1]), ws[2])
    in_front = w_min > 0
    safe_w = torch.where(in_front, ws, torch.ones_like(ws))
    px, py = xs / safe_w, ys / safe_w
    limit = float(max(w, h) + 1)
    lo_x = torch.minimum(torch.minimum(px[0], px[1]), px[2])
    hi_x = torch.maximum(torch.maximum(px[0], px[1]), px[2])
    lo_y = torch.minimum(torch.minimum(py[0], py[1]), py[2])
    hi_y = torch.maximum(torch.maximum(py[0], py[1]), py[2])
    lo_x, lo_y = (torch.where(in_front, v, torch.zeros_like(v)) for v in (lo_x, lo_y))
    hi_x, hi_y = (torch.where(in_front, v, torch.full_like(v, limit)) for v in (hi_x, hi_y))
    # pixel (r, c) has its center at (c + ½, r + ½)
    c0 = torch.ceil(lo_x.nan_to_num(0.0).clamp(-1.0, limit) - 0.5).clamp_min(0)
    r0 = torch.ceil(lo_y.nan_to_num(0.0).clamp(-1.0, limit) - 0.5).clamp_min(0)
    c1 = torch.floor(hi_x.nan_to_num(limit).clamp(-1.0, limit) - 0.5).clamp_max(w - 1)
    r1 = torch.floor(hi_y.nan_to_num(limit).clamp(-1.0, limit) - 0.5).clamp_max(h - 1)
    drawable = (w_max >= near) & (w_min <= far) & (c1 >= c0) & (r1 >= r0)
    idx = drawable.nonzero().squeeze(1)
    box = torch.stack([c0, r0, c1, r1], -1).index_select(0, idx).long()
    return box, idx


def _expand_blocks(box: Tensor, max_block: int) -> tuple[Tensor, Tensor, Tensor]:
    """Cover boxes (G,4) with blocks: per block its box (owner), anchor (c, r) and size (sx, sy)."""
    sizes = torch.tensor(_block_sizes(max_block), device=box.device)
    bw = box[:, 2] - box[:, 0] + 1
    bh = box[:, 3] - box[:, 1] + 1
    sx = sizes[torch.bucketize(bw.clamp_max(max_block), sizes)]
    sy = sizes[torch.bucketize(bh.clamp_max(max_block), sizes)]
    nx = (bw + sx - 1) // sx
    ny = (bh + sy - 1) // sy
    counts = nx * ny
    owner = torch.repeat_interleave(torch.arange(len(box), device=box.device), counts)
    start = torch.cumsum(counts, 0) - counts
    per_box = torch.stack([start, nx, sx, sy, box[:, 0], box[:, 1]], -1).index_select(0, owner)
    start_o, nx_o, sx_o, sy_o, c0_o, r0_o = per_box.unbind(-1)
    local = torch.arange(len(owner), device=box.device) - start_o
    by = torch.div(local, nx_o, rounding_mode="floor")
    bx = local - by * nx_o
    anchor = torch.stack([c0_o + bx * sx_o, r0_o + by * sy_o], -1)
    return owner, anchor, torch.stack([sx_o, sy_o], -1)


@torch.no_grad()
def _zbuffer(
    hv: Tensor,
    batch: int,
    n_faces: int,
    resolution: tuple[int, int],
    near: float,
    far: float,
    max_block: int,
    chunk_elements: int,
    cull_backfaces: bool = False,
) -> Tensor:
    """(B·H·W,) int64 keys ``inverse_depth_bits << 32 | (2³² − 1 − face)``, max-reduced (empty: −1).

    hv: (B·F,3,3) homogeneous pixel coordinates of the faces of all views (no autograd).
    Edge functions are linear here, ``D_i = E_i0·x + E_i1·y + E_i2`` with ``E_i = h_j × h_k``
    in coordinates centered on the image (small products), evaluated separably per block
    (a column part plus a row part). A shared edge has exactly negated E and so exactly
    negated D in its two faces: no pixel falls through the crack. ``cull_backfaces`` drops
    faces in front of the eye that wind clockwise in the image (det > 0: seen from behind).
    """
    h, w = resolution
    device, dtype = hv.device, hv.dtype
    keys = torch.full((batch * h * w,), -1, dtype=torch.long, device=device)
    comps = hv.permute(2, 1, 0).reshape(9, -1).contiguous()  # rows X0..X2, Y0..Y2, w0..w2
    box, face_idx = _bin_faces(comps, resolution, near, far)
    comps = comps.index_select(1, face_idx)
    # edge coefficients E_i = h_j × h_k (image-centered coordinates) as (9,G') rows
    cw = comps[6:9]
    cx = comps[0:3] - (w / 2.0) * cw
    cy = comps[3:6] - (h / 2.0) * cw
    j, k = (1, 2, 0), (2, 0, 1)
    e_x = torch.stack(
        [cy[j[i]] * cw[k[i]] - cw[j[i]] * cy[k[i]] for i in range(3)]
    )  # (3,G'): coefficient of x
    e_y = torch.stack([cw[j[i]] * cx[k[i]] - cx[j[i]] * cw[k[i]] for i in range(3)])  # of y
    e_1 = torch.stack([cx[j[i]] * cy[k[i]] - cy[j[i]] * cx[k[i]] for i in range(3)])  # constant
    det = cx[0] * e_x[0] + cy[0] * e_y[0] + cw[0] * e_1[0]
    finite = torch.isfinite(e_x).all(0) & torch.isfinite(e_y).all(0) & torch.isfinite(e_1).all(0)
    drawn = (det != 0) & finite
    if cull_backfaces:
        drawn &= ~((det > 0) & (cw > 0).all(0))
    keep = drawn.nonzero().squeeze(1)
    if len(keep) == 0:
        return keys
    box, face_idx, det = (
        box.index_select(0, keep),
        face_idx.index_select(0, keep),
        det.index_select(0, keep),
    )
    sign = torch.sign(det)  # inside: all sign·D ≥ 0
    e = (
        torch.stack([e_x, e_y, e_1], -1).index_select(1, keep).permute(1, 0, 2)
        * sign[:, None, None]
    )
    inv_plane = e.sum(1) / det.abs()[:, None]  # 1/view depth = ΣD/det, linear in (x, y)
    view_of = torch.div(face_idx, n_faces, rounding_mode="floor")
    owner, anchor, size = _expand_blocks(box, max_block)
    # per block: the edge coefficients, the inverse-depth plane at the anchor pixel and its
    # steps, and (pixel index of the anchor << 32 | 2³² − 1 − face) for the keys
    e_blk = e.reshape(-1, 9).index_select(0, owner)
    x0 = (anchor[:, 0] + 0.5 - w / 2.0).to(dtype)
    y0 = (anchor[:, 1] + 0.5 - h / 2.0).to(dtype)
    inv_o = inv_plane.index_select(0, owner)
    inv_blk = torch.cat([inv_o, x0[:, None], y0[:, None]], -1)  # plane, anchor x, anchor y
    low = torch.iinfo(torch.int32).max * 2 + 1  # 2³² − 1
    anchor_pix = view_of.index_select(0, owner) * (h * w) + anchor[:, 1] * w + anchor[:, 0]
    tag_blk = (anchor_pix << 32) | (low - (face_idx % n_faces).index_select(0, owner))
    end_blk = box.index_select(0, owner)[:, 2:] - anchor  # last column/row offset inside the box
    n_sizes = max_block + 1
    size_code = size[:, 0] * n_sizes + size[:, 1]
    inv_lo, inv_hi = 1.0 / far, 1.0 / near
    for code in torch.unique(size_code).tolist():
        sx, sy = code // n_sizes, code % n_sizes
        sel = (size_code == code).nonzero().squeeze(1)
        dx = torch.arange(sx, device=device)
        dy = torch.arange(sy, device=device)
        step = max(1, chunk_elements // (sx * sy))
        for s in range(0, len(sel), step):
            blk = sel[s : s + step]
            eb = e_blk.index_select(0, blk).reshape(-1, 3, 3)  # (P, edge, coefficient)
            x = x0.index_select(0, blk)[:, None] + dx.to(dtype)  # (P,Sx)
            y = y0.index_select(0, blk)[:, None] + dy.to(dtype)  # (P,Sy)
            col_part = eb[:, :, 0:1] * x[:, None, :]  # (P,3,Sx)
            row_part = eb[:, :, 1:2] * y[:, None, :] + eb[:, :, 2:3]  # (P,3,Sy)
            # pixels past the box end fail edge 0
            end = end_blk.index_select(0, blk)
            col_part[:, 0].masked_fill_(dx > end[:, 0:1], -math.inf)
            row_part[:, 0].masked_fill_(dy > end[:, 1:2], -math.inf)
            inside = (row_part[:, 0, :, None] + col_part[:, 0, None, :]) >= 0
            inside &= (row_part[:, 1, :, None] + col_part[:, 1, None, :]) >= 0
            inside &= (row_part[:, 2, :, None] + col_part[:, 2, None, :]) >= 0
            hit = inside.reshape(-1).nonzero().squeeze(1)
            if len(hit) == 0:
                continue
            k = blk.index_select(0, torch.div(hit, sx * sy, rounding_mode="floor"))
            rem = hit % (sx * sy)
            iy = torch.div(rem, sx, rounding_mode="floor")
            ix = rem - iy * sx
            plane = inv_blk.index_select(0, k)
            # (P_0·x + P_1·y) + P_2 at the pixel center itself (x, y exact: small half-integers)
            px = plane[:, 3] + ix.to(dtype)
            py = plane[:, 4] + iy.to(dtype)
            inv = (plane[:, 0] * px + plane[:, 1] * py) + plane[:, 2]
            tag = tag_blk.index_select(0, k)
            pix = (tag >> 32) + iy * w + ix
            key = (inv.float().view(torch.int32).long() << 32) | (tag & _LOW32)
            key = torch.where((inv >= inv_lo) & (inv <= inv_hi), key, -1)
            keys.scatter_reduce_(0, pix, key, reduce="amax", include_self=True)
    return keys


def zbuffer_consts(near: float, far: float, cull_backfaces: bool, dtype) -> np.ndarray:
    """(5,) the depth range and culling of the compiled z-buffer: near, far, 1/far, 1/near,
    and 1 to cull faces seen from behind, in the dtype of the coordinates."""
    return np.array([near, far, 1.0 / far, 1.0 / near, float(cull_backfaces)], dtype=dtype)


def face_topology(faces: Tensor, kernels: ModuleType | None) -> Tensor:
    """(F,3) long :func:`edge_topology` of faces (F,3), by the compiled kernel when
    ``kernels`` (:func:`cpu_kernels_for`) is given."""
    if kernels is not None and len(faces):
        return torch.from_numpy(
            kernels.edge_topology(faces.contiguous().numpy(), int(faces.max()) + 1)
        )
    return edge_topology(faces)


def check_face_indices(faces: Tensor, n_verts: int) -> None:
    """Raise :class:`RenderError` unless every index of faces (F,3) lies in [0, n_verts)."""
    if len(faces) and (int(faces.min()) < 0 or int(faces.max()) >= n_verts):
        raise RenderError(
            f"face indices must lie in [0, {n_verts}), got [{int(faces.min())}, {int(faces.max())}]"
        )


def cpu_kernels_for(x: Tensor, backend: Backend) -> ModuleType | None:
    """The compiled CPU kernels (:mod:`.cpu`) when ``backend`` asks for them or
    ``"auto"`` allows them for tensor x (float32/float64 on CPU, numba importable), else None."""
    if backend not in BACKENDS:
        raise RenderError(f"unknown backend {backend!r} (one of {', '.join(BACKENDS)})")
    if backend == "torch":
        return None
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64):
        if backend == "numba":
            raise RenderError(
                f"backend 'numba' needs float32/float64 CPU tensors, got {x.dtype} on {x.device}"
            )
        return None
    try:
        return importlib.import_module("textmesh4d.render.cpu")
    except ImportError:
        if backend == "numba":
            raise RenderError(
                "backend 'numba' needs the numba package (pip install numba)"
            ) from None
        return None


def rasterize(
    pos: Tensor,
    faces: Tensor,
    resolution: tuple[int, int],
    *,
    near: float = 0.01,
    far: float = 100.0,
    derivatives: bool = False,
    cull_backfaces: bool = False,
    max_block: int = 16,
    chunk_elements: int = 1 << 22,
    backend: Backend = "auto",
) -> Fragments:
    """Rasterize triangles given in clip space, for B views at once.

    pos: (B,V,4) float clip-space vertices (OpenGL: x right, y up, w = view depth), or
    (V,4) for one view. faces: (F,3) long. resolution: (H, W); image row 0 is the top
    (NDC y = +1). Pixels whose surface point has view depth outside [near, far] are not
    drawn; faces entirely behind the eye, degenerate faces and faces that cover no pixel
    center are dropped. Both windings are drawn unless ``cull_backfaces``, which drops the
    faces seen from behind (counter-clockwise faces, OpenGL's front, are kept; faces that
    straddle the eye plane are always drawn).

    ``derivatives`` also computes the screen-space derivatives of the barycentrics (for
    mip-mapped texturing). ``max_block`` (pixels per side) and ``chunk_elements`` bound the
    work arrays; they change speed and memory, never the result.

    ``backend`` picks the visibility pass: ``"numba"`` the compiled CPU kernel
    (:func:`.cpu.zbuffer`, CPU tensors only), ``"torch"`` batched PyTorch (any
    device), ``"auto"`` numba for float32/float64 CPU tensors when it imports, else torch.
    Both give the same face ids bit for bit.
    """
    if pos.ndim == 2:
        pos = pos[None]
    if pos.ndim != 3 or pos.shape[-1] != 4:
        raise RenderError(f"clip positions must be (B,V,4), got {tuple(pos.shape)}")
    if faces.ndim != 2 or faces.shape[-1] != 3 or faces.dtype not in (torch.int32, torch.int64):
        raise RenderError(f"faces must be (F,3) integer, got {tuple(faces.shape)} {faces.dtype}")
    faces = faces.long().to(pos.device)
    b, n_verts = pos.shape[:2]
    n_faces = faces.shape[0]
    check_face_indices(faces, n_verts)
    h, w = int(resolution[0]), int(resolution[1])
    if h <= 0 or w <= 0:
        raise RenderError(f"resolution must be positive, got {resolution}")
    if not 1 <= max_block <= 256:
        raise RenderError(f"max_block must be in [1, 256], got {max_block}")
    hv_verts = homogeneous_pixels(pos, (h, w)).reshape(-1, 3)  # (B·V,3), autograd on
    kernels = cpu_kernels_for(pos, backend)
    if kernels is not None:
        hv_np = hv_verts.detach().reshape(b, n_verts, 3).contiguous().numpy()
        pixel, face = (
            torch.from_numpy(a)
            for a in kernels.zbuffer(
                hv_np,
                faces.numpy(),
                np.array([h, w], dtype=np.int64),
                zbuffer_consts(near, far, cull_backfaces, hv_np.dtype),
            )
        )
    else:
        with torch.no_grad():
            hv_faces = (
                hv_verts.reshape(b, n_verts, 3).index_select(1, faces.reshape(-1)).reshape(-1, 3, 3)
            )
        keys = _zbuffer(
            hv_faces, b, n_faces, (h, w), near, far, max_block, chunk_elements, cull_backfaces
        )
        del hv_faces
        pixel = (keys >= 0).nonzero().squeeze(1)
        face = _LOW32 - (keys.index_select(0, pixel) & _LOW32)
    # differentiable recomputation for the winning face only
    if kernels is not None:
        bary, view_depth = kernels.Barycentrics.apply(
            hv_verts.reshape(b, n_verts, 3), faces, face, pixel, (h, w)
        )
    if kernels is None or derivatives:
        view = torch.div(pixel, h * w, rounding_mode="floor")
        rem = pixel - view * (h * w)
        row = torch.div(rem, w, rounding_mode="floor")
        col = rem - row * w
        corners = faces.index_select(0, face) + (view * n_verts)[:, None]
        pc, pr = col.to(pos.dtype) + 0.5, row.to(pos.dtype) + 0.5
    if kernels is None:
        hg = hv_verts.index_select(0, corners.reshape(-1)).reshape(-1, 3, 3)  # (N,3,3)
        d = _edge_values(hg, pc, pr)  # (N,3)
        bary = d / d.sum(-1, keepdim=True)
        view_depth = (bary * hg[..., 2]).sum(-1)
    bary_dc = bary_dr = None
    if derivatives:
        # screen derivatives: dD_i/dc = w_k·Y'_j − w_j·Y'_k, dD_i/dr = w_j·X'_k − w_k·X'_j
        with torch.no_grad():
            hd = hv_verts.detach().index_select(0, corners.reshape(-1)).reshape(-1, 3, 3)
            cw = hd[..., 2]
            xs = hd[..., 0] - pc[:, None] * cw
            ys = hd[..., 1] - pr[:, None] * cw
            j, k = [1, 2, 0], [2, 0, 1]
            d_dc = cw[:, k] * ys[:, j] - cw[:, j] * ys[:, k]
            d_dr = cw[:, j] * xs[:, k] - cw[:, k] * xs[:, j]
            dsum = (xs[:, j] * ys[:, k] - ys[:, j] * xs[:, k]).sum(-1, keepdim=True)
            bd, sd = bary.detach(), dsum
            bary_dc = (d_dc - bd * d_dc.sum(-1, keepdim=True)) / sd
            bary_dr = (d_dr - bd * d_dr.sum(-1, keepdim=True)) / sd
    return Fragments(pixel, face, bary, bary_dc, bary_dr, view_depth, b, (h, w))


def _per_view(attr: Tensor, batch: int, what: str) -> Tensor:
    if attr.ndim == 2:
        return attr[None]
    if attr.ndim != 3 or attr.shape[0] not in (1, batch):
        raise RenderError(
            f"{what} must be (N,C) or (B,N,C) with B={batch}, got {tuple(attr.shape)}"
        )
    return attr


def interpolate_fragments(
    attr: Tensor,
    frags: Fragments,
    faces: Tensor,
    *,
    derivatives: bool = False,
    backend: Backend = "auto",
) -> Tensor | tuple[Tensor, Tensor, Tensor]:
    """Per-fragment (N,C) values of attributes attr (V,C) or (B,V,C) indexed by faces (F,3).

    ``faces`` may be the mesh faces (vertex attributes) or per-corner indices into
    face-varying attributes (e.g. ``uv_faces``). With ``derivatives`` also returns the
    (N,C) screen-space derivatives per pixel step right and down (not differentiable).
    ``backend`` as in :func:`rasterize` (the compiled kernels fuse gather and weighting).
    """
    attr = _per_view(attr, frags.batch, "attribute")
    faces = faces.long().to(attr.device)
    corner = faces.index_select(0, frags.face)  # (N,3)
    view = frags.view if attr.shape[0] > 1 else torch.zeros_like(frags.face)
    n_attr = attr.shape[1]
    flat_index = (corner + (view * n_attr)[:, None]).reshape(-1)
    n_ch = attr.shape[-1]
    if derivatives and (frags.bary_dc is None or frags.bary_dr is None):
        raise RenderError(
            "these fragments carry no screen derivatives: rasterize(..., derivatives=True)"
        )
    kernels = cpu_kernels_for(attr, backend)
    if kernels is not None:
        rows = attr.reshape(-1, n_ch)
        index = flat_index.reshape(-1, 3)
        value = kernels.interpolate_values(frags.bary.to(attr.dtype), rows, index)
        if not derivatives:
            return value
        ddc, ddr = (
            kernels.interpolate_values(d.to(attr.dtype), rows, index, differentiable=False)
            for d in (frags.bary_dc, frags.bary_dr)
        )
        return value, ddc, ddr
    a = attr.reshape(-1, n_ch).index_select(0, flat_index).reshape(-1, 3, n_ch)  # (N,3,C)
    value = torch.bmm(frags.bary.to(a.dtype)[:, None, :], a).squeeze(1)
    if not derivatives:
        return value
    a = a.detach()
    ddc = torch.bmm(frags.bary_dc.to(a.dtype)[:, None, :], a).squeeze(1)
    ddr = torch.bmm(frags.bary_dr.to(a.dtype)[:, None, :], a).squeeze(1)
    return value, ddc, ddr


def interpolate(
    attr: Tensor, frags: Fragments, faces: Tensor, *, fill: float = 0.0, backend: Backend = "auto"
) -> Tensor:
    """Dense (B,H,W,C) image of attributes attr (V,C) or (B,V,C) over faces (F,3); ``fill`` in the background.

    Differentiable w.r.t. ``attr`` and, through the barycentrics, the clip positions.
    """
    return frags.scatter(interpolate_fragments(attr, frags, faces, backend=backend), fill)


def edge_topology(faces: Tensor) -> Tensor:
    """(F,3) long: the face across edge i of each face (edge i is opposite corner i), −1 on boundaries.

    Non-manifold edges pair up their faces two by two in sorted order.
    """
    faces = faces.long()
    n_faces = faces.shape[0]
    if n_faces == 0:
        return faces.new_zeros((0, 3))
    a = faces[:, [1, 2, 0]].reshape(-1)
    b = faces[:, [2, 0, 1]].reshape(-1)
    n_v = int(faces.max()) + 1
    key = torch.minimum(a, b) * n_v + torch.maximum(a, b)
    order = torch.argsort(key, stable=True)
    k = key[order]
    first = torch.ones_like(k, dtype=torch.bool)
    first[1:] = k[1:] != k[:-1]
    pos = torch.arange(len(k), device=k.device)
    group_start = torch.cummax(torch.where(first, pos, torch.zeros_like(pos)), 0).values
    rank = pos - group_start
    partner = torch.where(rank % 2 == 0, pos + 1, pos - 1).clamp(0, len(k) - 1)
    paired = k[partner] == k
    paired &= partner != pos
    opposite = torch.full_like(key, -1)
    opposite[order] = torch.where(paired, torch.div(order[partner], 3, rounding_mode="floor"), -1)
    return opposite.reshape(n_faces, 3)
