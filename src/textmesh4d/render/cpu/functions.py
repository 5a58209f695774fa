"""The autograd Functions of the compiled CPU path, which the rasterizer and the facade call.

Each Function takes CPU tensors in float32 or float64, hands NumPy views of them to the
kernels of the other modules of this package and returns tensors in the input's dtype:
``Barycentrics``, ``interpolate_values`` (``_Interpolate``), ``Antialias``, ``Composite``,
``Shade``, ``GeometryImage``, ``VertexNormals`` and ``PixelCoordinates`` for the fragment
path and the facade's pieces, and ``RenderPass`` for the facade's one-pass render, whose
two kernels (:mod:`.forward`, :mod:`.backward`) run without the GIL on contiguous ranges of
views in threads of its own (:func:`view_ranges`; docs/rendering.md, "Threads over views").
The one-pass render's images come from ``RenderBuffers`` or huge-page memory
(:mod:`..buffers`; docs/rendering.md, "Output images on huge pages", "Reused output
memory").
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from torch import Tensor

from .. import buffers
from .antialias import antialias_apply, antialias_backward
from .backward import _render_backward
from .forward import _render_forward
from .fragments import (
    _barycentrics_backward,
    _barycentrics_forward,
    _composite_backward,
    _composite_forward,
    _geometry_backward,
    _geometry_forward,
    _interpolate_backward,
    _interpolate_forward,
)
from .shading import _shade_fragments
from .vertices import (
    _pixel_coordinates_backward,
    _pixel_coordinates_forward,
    _vertex_normals_backward,
    _vertex_normals_forward,
)


class Barycentrics(torch.autograd.Function):
    """Differentiable perspective-correct barycentrics and view depth of fragments (CPU).

    ``Barycentrics.apply(hv, faces, face, pixel, resolution)`` with hv (B,V,3) homogeneous
    pixel coordinates (autograd), faces (F,3) long, face and pixel (N,) long visible face and
    flat pixel index of each fragment, resolution (H, W) → bary (N,3), view_depth (N,).
    """

    @staticmethod
    def forward(ctx, hv, faces, face, pixel, resolution):
        hv_d = hv.detach().contiguous()
        bary = hv_d.new_empty((face.shape[0], 3))
        depth = hv_d.new_empty(face.shape[0])
        res = np.array(resolution, dtype=np.int64)
        arrays = (hv_d.numpy(), faces.numpy(), face.numpy(), pixel.numpy(), res)
        _barycentrics_forward(*arrays, bary.numpy(), depth.numpy())
        ctx.save_for_backward(hv_d, faces, face, pixel, bary)
        ctx.resolution = res
        return bary, depth

    @staticmethod
    def backward(ctx, grad_bary, grad_depth):
        hv, faces, face, pixel, bary = ctx.saved_tensors
        gb = torch.zeros_like(bary) if grad_bary is None else grad_bary.contiguous().to(bary.dtype)
        gz = (
            bary.new_zeros(len(bary))
            if grad_depth is None
            else grad_depth.contiguous().to(bary.dtype)
        )
        grad_hv = torch.zeros_like(hv)
        arrays = (hv.numpy(), faces.numpy(), face.numpy(), pixel.numpy(), ctx.resolution)
        _barycentrics_backward(*arrays, bary.numpy(), gb.numpy(), gz.numpy(), grad_hv.numpy())
        return grad_hv, None, None, None, None


def interpolate_values(
    weights: Tensor, attr: Tensor, index: Tensor, *, differentiable: bool = True
) -> Tensor:
    """(N,C) ``Σ_k weights[n,k]·attr[index[n,k]]`` for weights (N,3), attr (R,C), index (N,3) long.

    Differentiable w.r.t. weights and attr (backward in compiled kernels) unless
    ``differentiable`` is False.
    """
    if differentiable and torch.is_grad_enabled() and (weights.requires_grad or attr.requires_grad):
        return _Interpolate.apply(weights, attr, index)
    return _interpolated(weights.detach().contiguous(), attr.detach().contiguous(), index)


def _interpolated(weights: Tensor, attr: Tensor, index: Tensor) -> Tensor:
    """:func:`interpolate_values` of contiguous, detached weights and attr, without autograd."""
    out = attr.new_empty((index.shape[0], attr.shape[1]))
    _interpolate_forward(weights.numpy(), attr.numpy(), index.numpy(), out.numpy())
    return out


class _Interpolate(torch.autograd.Function):
    @staticmethod
    def forward(ctx, weights: Tensor, attr: Tensor, index: Tensor):
        w_c, a_c = weights.detach().contiguous(), attr.detach().contiguous()
        ctx.save_for_backward(w_c, a_c, index)
        return _interpolated(w_c, a_c, index)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        weights, attr, index = ctx.saved_tensors
        g = grad_out.contiguous().to(attr.dtype)
        grad_w = weights.new_empty(weights.shape if ctx.needs_input_grad[0] else (0, 3))
        grad_a = torch.zeros_like(attr) if ctx.needs_input_grad[1] else attr.new_empty((0, 1))
        _interpolate_backward(
            weights.numpy(), attr.numpy(), index.numpy(), g.numpy(), grad_w.numpy(), grad_a.numpy()
        )
        grad_w = grad_w if ctx.needs_input_grad[0] else None
        grad_a = grad_a if ctx.needs_input_grad[1] else None
        return grad_w, grad_a, None


class Antialias(torch.autograd.Function):
    """Differentiable silhouette blending of :func:`antialias_apply` (CPU).

    ``Antialias.apply(color, proj, pairs, resolution)`` with color (P,C) flat images
    (P = B·H·W), proj (B·V,2) projected vertices in pixels (autograd), pairs (M,4) long from
    :func:`silhouette_pairs`, resolution (H, W) → (P,C).
    """

    @staticmethod
    def forward(ctx, color: Tensor, proj: Tensor, pairs: Tensor, resolution: tuple[int, int]):
        c = color.detach().contiguous()
        p = proj.detach().contiguous().to(c.dtype)
        out = c.clone()
        res = np.array(resolution, dtype=np.int64)
        antialias_apply(c.numpy(), p.numpy(), pairs.numpy(), res, out.numpy())
        ctx.save_for_backward(c, p, pairs)
        ctx.resolution = res
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        color, proj, pairs = ctx.saved_tensors
        g = grad_out.contiguous().to(color.dtype)
        grad_color = g.clone()
        grad_proj = torch.zeros_like(proj)
        antialias_backward(
            color.numpy(),
            proj.numpy(),
            pairs.numpy(),
            ctx.resolution,
            g.numpy(),
            grad_color.numpy(),
            grad_proj.numpy(),
        )
        return grad_color, grad_proj, None, None


class Composite(torch.autograd.Function):
    """Fragments over a background with coverage in one pass (CPU).

    ``Composite.apply(color, pixel, background)`` with color (N,C) per fragment, pixel (N,)
    long flat pixel indices, background (B,H,W,C) (may be broadcast: zero strides) →
    (B,H,W,C+1): the color where a fragment is, the background elsewhere, and an alpha
    channel (1 at fragments, 0 elsewhere). Differentiable w.r.t. color and background.
    """

    @staticmethod
    def forward(ctx, color: Tensor, pixel: Tensor, background: Tensor):
        b, h, w, n_ch = background.shape
        c = color.detach().contiguous().to(background.dtype)
        out = c.new_empty((b * h * w, n_ch + 1))
        _composite_forward(c.numpy(), pixel.numpy(), background.detach().numpy(), out.numpy())
        ctx.save_for_backward(pixel)
        ctx.shape = (b, h, w, n_ch)
        return out.reshape(b, h, w, n_ch + 1)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        (pixel,) = ctx.saved_tensors
        b, h, w, n_ch = ctx.shape
        g = grad_out.reshape(b * h * w, n_ch + 1).contiguous()
        grad_color = g.new_empty((pixel.shape[0], n_ch))
        want_bg = ctx.needs_input_grad[2]
        grad_bg = g.new_empty((b * h * w, n_ch) if want_bg else (0, n_ch))
        _composite_backward(pixel.numpy(), g.numpy(), grad_color.numpy(), grad_bg.numpy())
        return grad_color, None, grad_bg.reshape(b, h, w, n_ch) if want_bg else None


class Shade(torch.autograd.Function):
    """Interpolation of normals and albedo, normalization and shading of fragments in one
    compiled pass (CPU), as the facade's PyTorch path computes them.

    ``Shade.apply(bary, normals, colors, albedo, points, light, faces, face, pixel, eye,
    consts, hw)`` with bary (N,3), normals (B|1,V,3), colors (B|1,V,3) or (0,V,3), albedo
    (N,3) or (0,3), light (B|1,3) (autograd on these five), points (B|1,V,3) and eye (B,3)
    (only for the facing test: no gradient), faces (F,3), face and pixel (N,) long, consts
    (3,) float64: mode, gray, ambient, and hw the pixels per view (see
    :func:`_shade_fragments`) → color (N,3), unit normal (N,3).
    """

    @staticmethod
    def forward(
        ctx, bary, normals, colors, albedo, points, light, faces, face, pixel, eye, consts, hw
    ):
        dt = bary.dtype
        tables = [
            t.detach().contiguous().to(dt)
            for t in (bary, normals, colors, albedo, points, eye, light, consts)
        ]
        index = [t.contiguous() for t in (faces, face, pixel)]
        color = bary.new_empty((bary.shape[0], 3))
        normal = bary.new_empty((bary.shape[0], 3))
        arrays = [t.numpy() for t in tables]
        none3 = np.empty((0, 3), arrays[0].dtype)
        none_v = np.empty((0, 0, 3), arrays[0].dtype)
        _shade_fragments(
            arrays[0], *(t.numpy() for t in index), hw, *arrays[1:], color.numpy(),
            normal.numpy(), none3, none3, none3, none_v, none_v, none3, none3,
        )  # fmt: skip
        ctx.save_for_backward(*tables, *index)
        ctx.hw = hw
        return color, normal

    @staticmethod
    def backward(ctx, grad_color, grad_normal):
        bary, *tables, faces, face, pixel = ctx.saved_tensors
        normals, colors, albedo, light = tables[0], tables[1], tables[2], tables[5]
        dt = bary.dtype
        g_c = torch.zeros_like(bary) if grad_color is None else grad_color.contiguous().to(dt)
        # no normal image gradient: 0 rows, not a zero-filled (N,3)
        g_n = bary.new_empty((0, 3)) if grad_normal is None else grad_normal.contiguous().to(dt)
        need = ctx.needs_input_grad
        grad_bary = torch.empty_like(bary)
        # the vertex tables and the light always get a gradient table (dropped when not
        # wanted): the kernel has no branch per table
        grads = [torch.zeros_like(t) for t in (normals, colors)]
        grads.append(torch.empty_like(albedo) if need[3] else albedo.new_empty((0, 3)))
        grads.append(torch.zeros_like(light))
        none3 = np.empty((0, 3), bary.numpy().dtype)
        _shade_fragments(
            bary.numpy(), faces.numpy(), face.numpy(), pixel.numpy(), ctx.hw,
            *(t.numpy() for t in tables), none3, none3, g_c.numpy(), g_n.numpy(),
            grad_bary.numpy(), *(g.numpy() for g in grads),
        )  # fmt: skip
        out = [g if need[i] else None for i, g in zip((1, 2, 3, 5), grads, strict=True)]
        return grad_bary, out[0], out[1], out[2], None, out[3], *([None] * 6)


class GeometryImage(torch.autograd.Function):
    """Dense normal and depth images of fragments in one pass (CPU).

    ``GeometryImage.apply(normal, depth, pixel, shape)`` with normal (N,3), depth (N,),
    pixel (N,) long flat pixel indices, shape (B, H, W) → (B,H,W,4): normal, then depth,
    0 where no fragment is. Differentiable w.r.t. normal and depth.
    """

    @staticmethod
    def forward(ctx, normal: Tensor, depth: Tensor, pixel: Tensor, shape: tuple[int, int, int]):
        n = normal.detach().contiguous()
        out = n.new_zeros((shape[0] * shape[1] * shape[2], 4))
        _geometry_forward(
            n.numpy(), depth.detach().contiguous().to(n.dtype).numpy(), pixel.numpy(), out.numpy()
        )
        ctx.save_for_backward(pixel)
        ctx.shape = shape
        return out.reshape(*shape, 4)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        (pixel,) = ctx.saved_tensors
        g = grad_out.reshape(-1, 4).contiguous()
        grad_normal = g.new_empty((pixel.shape[0], 3))
        grad_depth = g.new_empty(pixel.shape[0])
        _geometry_backward(pixel.numpy(), g.numpy(), grad_normal.numpy(), grad_depth.numpy())
        return grad_normal, grad_depth, None, None


class VertexNormals(torch.autograd.Function):
    """Area-weighted unit vertex normals in compiled kernels (CPU), as
    :func:`.shading.vertex_normals`: ``VertexNormals.apply(vertices (B,V,3), faces (F,3))``
    → (B,V,3), zero where no face is; differentiable w.r.t. vertices."""

    @staticmethod
    def forward(ctx, vertices: Tensor, faces: Tensor):
        v = vertices.detach().contiguous()
        f = faces.contiguous()
        acc = torch.zeros_like(v)
        normals = torch.empty_like(v)
        _vertex_normals_forward(v.numpy(), f.numpy(), acc.numpy(), normals.numpy())
        ctx.save_for_backward(v, f, acc, normals)
        return normals

    @staticmethod
    def backward(ctx, grad_normals: Tensor):
        v, f, acc, normals = ctx.saved_tensors
        grad = torch.zeros_like(v)
        g = grad_normals.contiguous().to(v.dtype)
        _vertex_normals_backward(
            v.numpy(), f.numpy(), acc.numpy(), normals.numpy(), g.numpy(), grad.numpy()
        )
        return grad, None


class PixelCoordinates(torch.autograd.Function):
    """Homogeneous pixel coordinates of the vertices in one pass (CPU):
    ``PixelCoordinates.apply(vertices (B|1,V,3), matrix (B,4,3))`` → (B,V,3), view b's row
    ``[x, y, z, 1]·matrix[b]`` (matrix: ``rasterizer.pixel_transform`` of the cameras).
    Differentiable w.r.t. both; a mesh shared by the views gets its gradient summed over
    them without a (B,V,3) intermediate."""

    @staticmethod
    def forward(ctx, vertices: Tensor, matrix: Tensor):
        v = vertices.detach().contiguous()
        m = matrix.detach().contiguous()
        hv = v.new_empty((m.shape[0], v.shape[1], 3))
        _pixel_coordinates_forward(v.numpy(), m.numpy(), hv.numpy())
        ctx.save_for_backward(v, m)
        return hv

    @staticmethod
    def backward(ctx, grad_hv: Tensor):
        v, m = ctx.saved_tensors
        need_vertices, need_matrix = ctx.needs_input_grad
        grad_v = torch.zeros_like(v)
        grad_m = torch.zeros_like(m) if need_matrix else m.new_empty((0, 4, 3))
        _pixel_coordinates_backward(
            v.numpy(), m.numpy(), grad_hv.contiguous().to(v.dtype).numpy(), grad_v.numpy(),
            grad_m.numpy(),
        )  # fmt: skip
        return (grad_v if need_vertices else None), (grad_m if need_matrix else None)


def view_ranges(n_views: int, threads: int) -> list[tuple[int, int]]:
    """Contiguous ranges (lo, hi) of n_views views for at most ``threads`` threads, as even as
    they can be (one range for one thread or one view)."""
    n = max(1, min(threads, n_views))
    cuts = [round(i * n_views / n) for i in range(n + 1)]
    return [(cuts[i], cuts[i + 1]) for i in range(n)]


def _run_ranges(kernel, ranges, args):
    """kernel(*args, lo, hi) for each view range, in threads when there are several (the
    kernels run without the GIL); their results in the ranges' order."""
    if len(ranges) == 1:
        return [kernel(*args(0), *ranges[0])]
    with ThreadPoolExecutor(len(ranges)) as pool:
        jobs = [pool.submit(kernel, *args(i), lo, hi) for i, (lo, hi) in enumerate(ranges)]
        return [job.result() for job in jobs]


class RenderPass(torch.autograd.Function):
    """Rasterize, shade, composite and antialias B views in one compiled pass (CPU).

    ``RenderPass.apply(hv, normals, colors, light, background, texels, faces, topology,
    points, eye, uvs, uv_faces, levels, tex_size, consts, shade, resolution, antialias,
    max_walk)`` with hv (B,V,3) homogeneous pixel coordinates, normals (B|1,V,3), colors
    (B|1,V,3) vertex colors or (0,V,3), light (B|1,3) unit directions toward the light,
    background (B,H,W,3) (may be broadcast), texels (R,3) the flattened mip pyramid of a
    texture or (0,3) — autograd on these six —, faces and topology (F,3) long, points
    (B|1,V,3) and eye (B,3) (the facing test), uvs (T,2) and uv_faces (F,3) long (0 rows:
    no texture), levels (L,3) long and tex_size (2,) (W, H) of ``texture_sampling.mip_levels``,
    consts (5,) near, far, 1/far, 1/near, cull, shade (3,) float64 mode, gray, ambient,
    resolution (H, W), antialias, max_walk, pool (a :class:`.buffers.RenderBuffers` for the
    images, or None), threads (the views are split into this many contiguous ranges, each
    rendered by a thread of its own, forward and backward) → rgb (B,H,W,3), alpha
    (B,H,W,1), face_id (B,H,W) int32 (not differentiable). The albedo: vertex colors, else
    the texture, else the constant gray. The images do not depend on the threads; the
    gradients of tables shared by views (one row, and the texels) are summed over the
    threads, so they may differ in the last bits.
    """

    @staticmethod
    def forward(
        ctx, hv, normals, colors, light, background, texels, faces, topology, points, eye, uvs,
        uv_faces, levels, tex_size, consts, shade, resolution, antialias, max_walk, pool,
        threads,
    ):  # fmt: skip
        dt = hv.dtype
        b = hv.shape[0]
        h, w = resolution
        tables = [
            t.detach().contiguous().to(dt)
            for t in (hv, normals, colors, points, eye, light, texels, uvs, tex_size)
        ]
        index = [t.contiguous() for t in (faces, topology, uv_faces, levels)]
        # images of a batch are large: from the caller's pool (no fresh pages to zero), or
        # fresh on huge pages (they fault 512× less often)
        new = buffers.empty if pool is None else pool.empty
        rgb = new((b * h * w, 3), dt)
        alpha = new((b * h * w,), dt)
        face_id = new((b, h, w), torch.int32)
        res = np.array([h, w], dtype=np.int64)
        hv_n, normals_n, colors_n, points_n, eye_n, light_n, texels_n, uvs_n, size_n = (
            t.numpy() for t in tables
        )
        faces_n, topology_n, uv_faces_n, levels_n = (t.numpy() for t in index)
        args = (
            hv_n, faces_n, res, consts.to(dt).numpy(), normals_n, colors_n, points_n, eye_n,
            light_n, shade.numpy(), background.detach().to(dt).numpy(), topology_n, max_walk,
            antialias, uvs_n, uv_faces_n, texels_n, levels_n, size_n, rgb.numpy(),
            alpha.numpy(), face_id.numpy(),
        )  # fmt: skip
        ranges = view_ranges(b, threads)
        parts = _run_ranges(_render_forward, ranges, lambda _: args)
        # each range's pairs are the first rows of its arrays (the rest is unused capacity)
        used = [(part[0][: part[2]], part[1][: part[2]]) for part in parts]
        if len(used) == 1:
            pairs, pair_colors = used[0]
        else:
            pairs = np.concatenate([p for p, _ in used])
            pair_colors = np.concatenate([c for _, c in used])
        ctx.save_for_backward(
            *tables,
            index[0],
            index[2],
            index[3],
            face_id,
            torch.from_numpy(pairs),
            torch.from_numpy(pair_colors),
        )
        ctx.shade, ctx.resolution, ctx.ranges = shade, res, ranges
        ctx.mark_non_differentiable(face_id)
        # unused outputs (alpha, face_id) get no zero-filled gradient images
        ctx.set_materialize_grads(False)
        return rgb.reshape(b, h, w, 3), alpha.reshape(b, h, w, 1), face_id

    @staticmethod
    def backward(ctx, grad_rgb, grad_alpha, _grad_face_id):
        saved = ctx.saved_tensors
        hv, normals, colors, points, eye, light, texels, uvs, size = saved[:9]
        faces, uv_faces, levels, face_id, pairs, pair_colors = saved[9:]
        need = ctx.needs_input_grad
        p = face_id.numel()
        g_rgb = hv.new_zeros((p, 3)) if grad_rgb is None else grad_rgb.reshape(p, 3)
        g_rgb = g_rgb.contiguous().to(hv.dtype)
        g_alpha = hv.new_empty(0) if grad_alpha is None else grad_alpha.reshape(p)
        g_alpha = g_alpha.contiguous().to(hv.dtype)
        grad_hv = torch.zeros_like(hv)
        # every table gets a gradient table (dropped when not wanted): no branch per pixel;
        # a thread writes only its views' rows, so tables shared by views (one row, and the
        # texels) get one per thread, summed after
        tables = (normals, colors, light, texels)
        ranges = ctx.ranges
        grads = [torch.zeros_like(t) for t in tables]
        private = [
            [g] + [torch.zeros_like(g) for _ in ranges[1:]]
            if len(ranges) > 1 and (t is texels or t.shape[0] != hv.shape[0])
            else [g] * len(ranges)
            for t, g in zip(tables, grads, strict=True)
        ]
        grad_bg = hv.new_zeros((p, 3) if need[4] else (0, 3))
        # the pairs come view after view: each range takes its own
        pair_view = pairs[:, 0].numpy() // (p // hv.shape[0])
        cuts = np.searchsorted(pair_view, [lo for lo, _ in ranges] + [ranges[-1][1]])
        shared = (
            hv.numpy(), faces.numpy(), ctx.resolution, normals.numpy(), colors.numpy(),
            points.numpy(), eye.numpy(), light.numpy(), ctx.shade.numpy(), face_id.numpy(),
        )  # fmt: skip
        rest = (
            uvs.numpy(), uv_faces.numpy(), texels.numpy(), levels.numpy(), size.numpy(),
            g_rgb.numpy(), g_alpha.numpy(), grad_hv.numpy(),
        )  # fmt: skip
        _run_ranges(
            _render_backward,
            ranges,
            lambda i: (
                *shared,
                pairs[cuts[i] : cuts[i + 1]].numpy(),
                pair_colors[cuts[i] : cuts[i + 1]].numpy(),
                *rest,
                *(own[i].numpy() for own in private),
                grad_bg.numpy(),
            ),
        )
        for g, own in zip(grads, private, strict=True):
            for extra in own[1:]:
                if extra is not g:
                    g += extra
        out = [t if need[i] else None for i, t in zip((1, 2, 3, 5), grads, strict=True)]
        bg = grad_bg.reshape(*face_id.shape, 3) if need[4] else None
        return grad_hv, out[0], out[1], out[2], bg, out[3], *([None] * 15)
