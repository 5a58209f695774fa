"""The renderer facade: ``render(vertices, faces, cameras, ...)`` → :class:`RenderOutput`.

Batched over B views; one mesh for all of them, or one per view (the frames of a 4D
mesh, ``vertices`` (B,V,3)). The rasterizer (:mod:`.rasterizer`) runs on any device in
PyTorch, and on CPU tensors through compiled kernels (:mod:`.cpu`) when numba
imports; on CUDA tensors the nvdiffrast backend is used when ``nvdiffrast.torch`` imports.
Differentiable w.r.t. vertices (interior pixels through the barycentrics, silhouettes
through :func:`~.antialias.antialias`), vertex colors and texture.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from textmesh4d.errors import RenderError
from textmesh4d.render import nvdiffrast_backend, texture_sampling
from textmesh4d.render import rasterizer as raster
from textmesh4d.render.antialias import MAX_WALK
from textmesh4d.render.antialias import antialias as antialias_image
from textmesh4d.render.buffers import RenderBuffers
from textmesh4d.render.camera import Cameras
from textmesh4d.render.rasterizer import Backend, Fragments, interpolate_fragments
from textmesh4d.render.shading import SHADING_MODES, lambert, normal_color, vertex_normals

NEUTRAL_GRAY = 0.7
"""Albedo of meshes rendered without vertex colors or texture."""


class RenderOutput:
    """Images of B views, rows from the top, float in the vertices' dtype.

    ``rgb`` and ``alpha`` are made by the render call; ``normal``, ``depth`` and
    ``face_id`` on first access, in the autograd mode of the render call (differentiable
    when it was: they join the graph of the call's inputs, so access them before that
    graph is freed by a backward pass), and a caller that needs only the color pays for
    nothing else.
    """

    def __init__(
        self,
        rgb: Tensor,
        alpha: Tensor,
        geometry: Callable[[], tuple[Tensor, Tensor, Tensor]],
    ) -> None:
        self.rgb = rgb
        """(B,H,W,3) shaded color composited over the background with ``alpha``."""
        self.alpha = alpha
        """(B,H,W,1) coverage in [0, 1] (fractional at antialiased silhouettes)."""
        self._geometry = geometry
        self._grad_mode = torch.is_grad_enabled()
        self._images: tuple[Tensor, Tensor, Tensor] | None = None

    def _geometry_images(self) -> tuple[Tensor, Tensor, Tensor]:
        if self._images is None:
            with torch.set_grad_enabled(self._grad_mode):
                self._images = self._geometry()
        return self._images

    @property
    def normal(self) -> Tensor:
        """(B,H,W,3) world-space unit normals (interpolated vertex normals), 0 in the background."""
        return self._geometry_images()[0]

    @property
    def depth(self) -> Tensor:
        """(B,H,W,1) view depth (distance along the viewing axis), 0 in the background."""
        return self._geometry_images()[1]

    @property
    def face_id(self) -> Tensor:
        """(B,H,W) long index of the visible face, −1 in the background."""
        return self._geometry_images()[2]


def _per_view(x: Tensor, batch: int, what: str, trailing: int) -> Tensor:
    """x with a leading view axis of size 1 or ``batch`` (x has ``trailing`` dims per view)."""
    if x.ndim == trailing:
        return x[None]
    if x.ndim != trailing + 1 or x.shape[0] not in (1, batch):
        raise RenderError(
            f"{what} must have {trailing} dims, or {trailing + 1} with B={batch} first; got {tuple(x.shape)}"
        )
    return x


def _background(
    background: Sequence[float] | Tensor, like: Tensor, batch: int, hw: tuple[int, int]
) -> Tensor:
    bg = torch.as_tensor(background, dtype=like.dtype, device=like.device)
    try:
        return torch.broadcast_to(bg, (batch, *hw, 3))
    except RuntimeError:
        raise RenderError(
            f"background must broadcast to (B,H,W,3), got {tuple(bg.shape)}"
        ) from None


def render(
    vertices: Tensor,
    faces: Tensor,
    cameras: Cameras,
    *,
    vertex_colors: Tensor | None = None,
    uvs: Tensor | None = None,
    uv_faces: Tensor | None = None,
    texture: Tensor | None = None,
    background: Sequence[float] | Tensor = (1.0, 1.0, 1.0),
    shading: str = "albedo",
    light_direction: Tensor | Sequence[float] | None = None,
    ambient: float = 0.3,
    antialias: bool = True,
    cull_backfaces: bool = False,
    backend: Backend = "auto",
    buffers: RenderBuffers | None = None,
    threads: int | None = None,
) -> RenderOutput:
    """Render a triangle mesh from B cameras.

    vertices: (V,3) one mesh for all views, or (B,V,3) one per view (B = len(cameras)).
    faces: (F,3) long. vertex_colors: (V,3) or (B,V,3) in [0, 1]. uvs: (T,2) texture
    coordinates (v = 0 at the image bottom, glTF/OBJ) indexed per corner by uv_faces (F,3),
    or (V,2) per vertex when uv_faces is None. texture: (Ht,Wt,3) or (B,Ht,Wt,3) in [0, 1],
    row 0 at the top; sampled trilinearly from a mip pyramid. Without colors or texture the
    albedo is a neutral gray. background: RGB (3,) or an image broadcastable to (B,H,W,3).

    shading: ``"albedo"`` (unlit), ``"lambert"`` (albedo·(ambient + (1 − ambient)·max(n·l, 0)),
    two-sided; the light shines from the camera when light_direction is None, else from the
    world-space direction light_direction (3,) or (B,3), pointing toward the light), or
    ``"normal"`` (world normals as (n + 1)/2). antialias: blend silhouette edges
    analytically (gives gradients w.r.t. silhouette vertex positions). cull_backfaces:
    skip faces seen from behind (clockwise on screen; meshes wound counter-clockwise seen
    from outside, as OpenGL and glTF): the same images for closed meshes seen from outside,
    in about half the rasterization time; leave it off for open surfaces (a flag, a cloth),
    whose back sides are seen.

    backend: ``"auto"`` uses nvdiffrast for CUDA tensors when it imports, the compiled CPU
    kernels (numba) for CPU tensors when numba imports, and the PyTorch rasterizer
    otherwise; ``"torch"`` or ``"numba"`` force our PyTorch or compiled CPU path.

    buffers: a :class:`~textmesh4d.render.RenderBuffers` that a loop passes to each of its
    calls: the compiled CPU path then writes its images into the memory of earlier images
    that are no longer referenced, instead of fresh pages (about 0.8 ms per 512² view).

    threads: CPU threads of the compiled CPU path, each rendering a contiguous share of the
    views, forward and backward (None: ``torch.get_num_threads()``, so ``torch.set_num_threads``
    governs it as it does PyTorch's own operations). The images are the same for any count;
    gradients of tables shared by the views are summed over the threads (the last bits may
    differ). One view takes one thread.
    """
    if not isinstance(cameras, Cameras):
        raise RenderError(f"cameras must be a Cameras batch, got {type(cameras).__name__}")
    if buffers is not None and not isinstance(buffers, RenderBuffers):
        raise RenderError(f"buffers must be a RenderBuffers, got {type(buffers).__name__}")
    if threads is None:
        threads = torch.get_num_threads()
    elif isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise RenderError(f"threads must be a positive integer or None, got {threads!r}")
    if shading not in SHADING_MODES:
        raise RenderError(f"unknown shading {shading!r} (one of {', '.join(SHADING_MODES)})")
    if not isinstance(vertices, Tensor) or not vertices.is_floating_point():
        raise RenderError("vertices must be a floating-point tensor (V,3) or (B,V,3)")
    batch = len(cameras)
    verts = _per_view(vertices, batch, "vertices", 2)
    if verts.shape[-1] != 3:
        raise RenderError(f"vertices must end in 3 coordinates, got {tuple(vertices.shape)}")
    faces = torch.as_tensor(faces, device=verts.device)
    if faces.ndim != 2 or faces.shape[-1] != 3 or faces.is_floating_point():
        raise RenderError(f"faces must be (F,3) integer, got {tuple(faces.shape)}")
    faces = faces.long()
    cams = cameras.to(device=verts.device, dtype=verts.dtype)
    h, w = cams.resolution

    # nvdiffrast draws both windings: culling takes our own path
    use_nvdiffrast = (
        backend == "auto" and not cull_backfaces and nvdiffrast_backend.available(verts)
    )
    kernels = None if use_nvdiffrast else raster.cpu_kernels_for(verts, backend)
    colors = None
    if texture is None and vertex_colors is not None:
        colors = _per_view(
            torch.as_tensor(vertex_colors, device=verts.device), batch, "vertex_colors", 2
        )
        if colors.shape[1:] != (verts.shape[1], 3):
            raise RenderError(f"vertex_colors must be (V,3) or (B,V,3), got {tuple(colors.shape)}")
        colors = colors.to(verts.dtype)
    to_light = None
    if shading == "lambert":
        if not 0.0 <= ambient <= 1.0:
            raise RenderError(f"ambient must be in [0, 1], got {ambient}")
        if light_direction is None:
            # the camera's back axis: a light at the camera
            to_light = cams.c2w[:, :3, 2].contiguous()
        else:
            ld = torch.as_tensor(light_direction, dtype=verts.dtype, device=verts.device)
            to_light = torch.nn.functional.normalize(
                _per_view(ld, batch, "light_direction", 1), dim=-1
            )
    bg = _background(background, verts, batch, (h, w))
    textured = None
    if texture is not None:
        textured = _texture_inputs(faces, verts, batch, uvs, uv_faces, texture)
    # the one-pass kernels have no gradient w.r.t. the uvs: those go through the fragments
    if kernels is not None and (textured is None or not textured[1].requires_grad):
        raster.check_face_indices(faces, verts.shape[1])
        rgb, alpha, geometry = _render_compiled(
            kernels, verts, faces, cams, colors, to_light, bg, shading, ambient, antialias,
            cull_backfaces, textured, buffers, threads,
        )  # fmt: skip
    else:
        pos = cams.transform_points(verts.expand(batch, -1, -1))  # (B,V,4)
        rgb, alpha, geometry = _render_fragments(
            kernels, verts, faces, cams, pos, colors, to_light, bg, shading, ambient, antialias,
            cull_backfaces, textured, use_nvdiffrast, backend,
        )  # fmt: skip
        if torch.is_grad_enabled() and pos.requires_grad and not rgb.requires_grad:
            # nothing visible: keep the images on the graph so backward() gives zero gradients
            zero = 0.0 * pos.sum()
            rgb, alpha = rgb + zero, alpha + zero
    return RenderOutput(rgb, alpha, geometry)


def _shade_consts(shading: str, ambient: float, kernels) -> Tensor:
    """(3,) float64 shading mode code, neutral gray and ambient for the compiled kernels."""
    return torch.tensor([kernels.SHADE_MODES[shading], NEUTRAL_GRAY, ambient], dtype=torch.float64)


def _render_compiled(
    kernels,
    verts,
    faces,
    cams,
    colors,
    to_light,
    bg,
    shading,
    ambient,
    antialias,
    cull,
    textured,
    pool,
    threads,
) -> tuple[Tensor, Tensor, Callable[[], tuple[Tensor, Tensor, Tensor]]]:
    """rgb, alpha and the lazy geometry images from the one-pass compiled CPU render
    (:class:`.cpu.RenderPass`): no fragment arrays, no intermediate images."""
    batch, (h, w) = len(cams), cams.resolution
    n_verts = verts.shape[1]
    # straight from the vertices (no clip-space (B,V,4) in between), autograd on
    hv = kernels.PixelCoordinates.apply(verts, raster.pixel_transform(cams))  # (B,V,3)
    normals = kernels.VertexNormals.apply(verts, faces)
    topology = raster.face_topology(faces, kernels) if antialias else torch.full_like(faces, -1)
    if textured is None:
        texels, levels, size = verts.new_empty((0, 3)), torch.zeros((1, 3), dtype=torch.long), None
        uvs, uv_faces = verts.new_empty((0, 2)), faces.new_empty((0, 3))
    else:
        tex, uvs, uv_faces = textured
        texels, levels = texture_sampling.mip_levels(tex, texture_sampling.MAX_MIP_LEVEL)
        size = (tex.shape[2], tex.shape[1])
    rgb, alpha, face_id = kernels.RenderPass.apply(
        hv,
        normals,
        verts.new_empty((0, n_verts, 3)) if colors is None else colors,
        verts.new_zeros((1, 3)) if to_light is None else to_light,
        bg,
        texels,
        faces,
        topology,
        verts,
        cams.eye,
        uvs,
        uv_faces,
        levels,
        torch.tensor(size or (1, 1), dtype=verts.dtype),
        torch.from_numpy(raster.zbuffer_consts(cams.near, cams.far, cull, np.float64)),
        _shade_consts(shading, ambient, kernels),
        (h, w),
        antialias,
        MAX_WALK,
        pool,
        threads,
    )

    def geometry() -> tuple[Tensor, Tensor, Tensor]:
        flat = face_id.reshape(-1)
        pixel = (flat >= 0).nonzero().squeeze(1)
        face = flat.index_select(0, pixel).long()
        bary, depth = kernels.Barycentrics.apply(hv, faces, face, pixel, (h, w))
        frags = Fragments(pixel, face, bary, None, None, depth, batch, (h, w))
        normal = torch.nn.functional.normalize(
            interpolate_fragments(normals, frags, faces, backend="numba"), dim=-1, eps=1e-20
        )
        images = kernels.GeometryImage.apply(normal, depth, pixel, (batch, h, w))
        return images[..., :3], images[..., 3:], face_id.long()

    return rgb, alpha, geometry


def _render_fragments(
    kernels, verts, faces, cams, pos, colors, to_light, bg, shading, ambient, antialias,
    cull, textured, use_nvdiffrast, backend,
) -> tuple[Tensor, Tensor, Callable[[], tuple[Tensor, Tensor, Tensor]]]:  # fmt: skip
    """rgb, alpha and the geometry images through :class:`~.rasterizer.Fragments`: the
    PyTorch path on any device, nvdiffrast on CUDA, and textured meshes on CPU (per-fragment
    kernels of :mod:`.cpu`)."""
    batch, (h, w) = len(cams), cams.resolution
    if use_nvdiffrast:
        frags = nvdiffrast_backend.rasterize(pos, faces, (h, w))
    else:
        frags = raster.rasterize(
            pos,
            faces,
            (h, w),
            near=cams.near,
            far=cams.far,
            derivatives=textured is not None,
            cull_backfaces=cull,
            backend=backend,
        )
    normals = (
        vertex_normals(verts, faces)
        if kernels is None
        else kernels.VertexNormals.apply(verts, faces)
    )
    albedo = None
    if textured is not None:
        albedo = _texture_albedo(frags, textured, backend)
    if kernels is not None:
        # interpolation, normalization and shading fused per fragment
        empty = verts.new_empty((0, verts.shape[1], 3))
        color, normal = kernels.Shade.apply(
            frags.bary,
            normals,
            empty if colors is None else colors,
            verts.new_empty((0, 3)) if albedo is None else albedo,
            verts,
            verts.new_zeros((1, 3)) if to_light is None else to_light,
            faces,
            frags.face,
            frags.pixel,
            cams.eye,
            _shade_consts(shading, ambient, kernels),
            h * w,
        )
        # rgb and alpha in one scatter over the background (alpha is binary before antialiasing)
        image = kernels.Composite.apply(color, frags.pixel, bg)
        geometry = kernels.GeometryImage.apply(normal, frags.view_depth, frags.pixel, (batch, h, w))
    else:
        color, normal = _shade_fragments(
            frags, faces, verts, normals, colors, albedo, cams, to_light, shading, ambient, backend
        )
        ones = torch.ones_like(frags.view_depth)[:, None]
        image = torch.cat([bg, torch.zeros_like(bg[..., :1])], -1).reshape(-1, 4)
        image = image.index_put(
            (frags.pixel,), torch.cat([color.to(verts.dtype), ones], -1)
        ).reshape(batch, h, w, 4)
        geometry = frags.scatter(torch.cat([normal, frags.view_depth[:, None]], -1))
    if antialias:
        if use_nvdiffrast:
            image = nvdiffrast_backend.antialias(image, frags, pos, faces)
        else:
            image = antialias_image(image, frags, pos, faces, backend=backend)
    return (
        image[..., :3],
        image[..., 3:],
        lambda: (geometry[..., :3], geometry[..., 3:], frags.face_id),
    )


def _shade_fragments(
    frags: Fragments,
    faces: Tensor,
    verts: Tensor,
    normals: Tensor,
    colors: Tensor | None,
    albedo: Tensor | None,
    cams: Cameras,
    to_light: Tensor | None,
    shading: str,
    ambient: float,
    backend: Backend,
) -> tuple[Tensor, Tensor]:
    """(color (N,3), unit normal (N,3)) per fragment in PyTorch (the reference path).

    normals, verts: (B|1,V,3); colors (B|1,V,3) vertex colors or None; albedo (N,3) per
    fragment (texture) or None; to_light (B|1,3) unit directions toward the light (lambert).
    """
    view = frags.view
    # one gather for every per-vertex attribute: normals, positions, colors
    attrs = [normals, verts] + ([] if colors is None else [colors])
    lead = max(a.shape[0] for a in attrs)
    values = interpolate_fragments(
        torch.cat([a.expand(lead, -1, -1) for a in attrs], -1), frags, faces, backend=backend
    )
    normal = torch.nn.functional.normalize(values[:, 0:3], dim=-1, eps=1e-20)
    point = values[:, 3:6]
    if albedo is None:
        if colors is not None:
            albedo = values[:, 6:9]
        else:
            albedo = torch.full(
                (len(frags.pixel), 3), NEUTRAL_GRAY, dtype=verts.dtype, device=verts.device
            )
    if shading == "albedo":
        return albedo, normal
    if shading == "normal":
        return normal_color(normal), normal
    # contiguous first: gathering rows of a strided view takes a slow path
    to_eye = cams.eye.contiguous().index_select(0, view) - point
    light = (
        to_light.index_select(0, view) if to_light.shape[0] > 1 else to_light.expand(len(view), 3)
    )
    return lambert(albedo, normal, light, to_eye, ambient), normal


def _texture_inputs(
    faces: Tensor,
    verts: Tensor,
    batch: int,
    uvs: Tensor | None,
    uv_faces: Tensor | None,
    tex: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """Checked texture (B|1,Ht,Wt,3), uvs (T,2) in the vertices' dtype and per-corner uv
    indices (F,3)."""
    if uvs is None:
        raise RenderError("a texture needs uvs (and uv_faces for face-varying UVs)")
    tex = _per_view(torch.as_tensor(tex, device=verts.device), batch, "texture", 3).to(verts.dtype)
    if tex.shape[-1] != 3:
        raise RenderError(f"texture must be (Ht,Wt,3) or (B,Ht,Wt,3), got {tuple(tex.shape)}")
    uvs = torch.as_tensor(uvs, device=verts.device).to(verts.dtype)
    corner = faces if uv_faces is None else torch.as_tensor(uv_faces, device=verts.device).long()
    if corner.shape != faces.shape:
        raise RenderError(f"uv_faces must be (F,3) like faces, got {tuple(corner.shape)}")
    if (
        uvs.ndim != 2
        or uvs.shape[-1] != 2
        or (corner.numel() and (int(corner.max()) >= uvs.shape[0] or int(corner.min()) < 0))
    ):
        raise RenderError(
            f"uvs must be (T,2) covering every index of uv_faces, got {tuple(uvs.shape)}"
        )
    return tex, uvs, corner


def _texture_albedo(
    frags: Fragments,
    textured: tuple[Tensor, Tensor, Tensor],
    backend: Backend,
) -> Tensor:
    """(N,3) albedo per fragment looked up in the texture (trilinear, mip-mapped)."""
    tex, uvs, corner = textured
    uv, uv_dc, uv_dr = interpolate_fragments(uvs, frags, corner, derivatives=True, backend=backend)
    return texture_sampling.texture(tex, uv, frags.view, uv_dc=uv_dc, uv_dr=uv_dr)
