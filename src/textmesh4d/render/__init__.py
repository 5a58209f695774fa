"""Rendering: cameras and a differentiable rasterizer (PyTorch; compiled CPU kernels with
numba and nvdiffrast on CUDA when importable). Imports no guidance.

Public API::

    from textmesh4d.render import Cameras, render
    cams = Cameras.orbit(elevation_deg=e, azimuth_deg=a, distance=2.0, fov_deg=40.0, resolution=(H, W))
    out = render(vertices, faces, cams, vertex_colors=colors)   # out.rgb (B,H,W,3), out.alpha (B,H,W,1)
"""

from __future__ import annotations

from textmesh4d.lazy import lazy_exports

_EXPORTS = {
    "Cameras": "camera",
    "render": "renderer",
    "RenderOutput": "renderer",
    "RenderBuffers": "buffers",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
