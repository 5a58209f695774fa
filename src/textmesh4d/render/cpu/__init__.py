"""Compiled CPU kernels of the rasterizer (numba), used by :mod:`..rasterizer` and the
facade for float32/float64 CPU tensors; the PyTorch code in :mod:`..rasterizer` is the
reference. One module per pass; docs/rendering.md ("Compiled CPU path") describes them and
the rules the kernels follow.

Modules, in the order a render runs them:

- :mod:`.common` — the shared constants (bands, lanes, chunk sizes, prefetch distances) and
  scalar helpers and LLVM intrinsics (``_ceil``, ``_floor``, ``_prefetch``, ``_max_no_nan``).
- :mod:`.setup` — face set-up (edge coefficients, pixel boxes, inverse-depth planes) and
  binning into bands.
- :mod:`.depth` — the z-buffer (coverage and depth test), :func:`zbuffer`.
- :mod:`.fragments` — barycentrics, attribute interpolation, compositing and the geometry
  images of the fragment path, forward and backward kernels.
- :mod:`.antialias` — edge topology, silhouette pairs and the analytic blend, forward and
  backward kernels.
- :mod:`.shading` — per-fragment shading and texture sampling helpers, and the fragment
  path's shading kernels.
- :mod:`.vertices` — vertex normals and homogeneous pixel coordinates, forward and backward.
- :mod:`.forward` — the one-pass render's forward kernel (rasterize, shade, composite and
  antialias band by band).
- :mod:`.backward` — the one-pass render's backward kernel.
- :mod:`.functions` — the autograd Functions the rasterizer and the facade call, and the
  view ranges of the threads.
- :mod:`._cache` — numba's cache stamped with all of the package's files (see below).

The autograd Functions and kernels:

- :func:`zbuffer` — visibility: the covered pixels and their visible face (no gradient).
- :class:`Barycentrics` — perspective-correct barycentrics and view depth of the winning
  faces, recomputed from the clip positions as the PyTorch path does (nvdiffrast's design),
  with a compiled backward.
- :func:`interpolate_values` — gather and weighting of vertex or face-varying attributes,
  with a compiled backward.
- :func:`edge_topology`, :func:`silhouette_pairs`, :class:`Antialias` — the face across each
  edge, the pixel pairs and silhouette edges of ``antialias``, and its analytic blend with a
  compiled backward.
- :class:`Shade` — the facade's interpolation of normals and albedo, normalization and
  shading per fragment in one pass, with a compiled backward.
- :class:`Composite` — fragments over the background with an alpha channel.
- :class:`GeometryImage` — the dense normal and depth images of the fragments.
- :class:`VertexNormals` — area-weighted unit vertex normals, with a compiled backward.
- :class:`PixelCoordinates` — the vertices' homogeneous pixel coordinates in every view.
- :class:`RenderPass` — the facade's whole render for vertex colors, a texture or a constant
  albedo: rasterization, shading, compositing and antialiasing in one forward kernel, view
  by view and band by band, and one backward kernel, each on a range of views (threads
  take disjoint ranges); no fragment arrays or intermediate images (see the section above
  :func:`_texture_views`).

:func:`zbuffer` follows exactly the coverage and depth rules of the PyTorch path
(``rasterizer._zbuffer``), evaluated in the same floating-point operations in the same
order, so both give the same face ids bit for bit:

- a face's homogeneous edge functions ``D_i = E_i0·x + E_i1·y + E_i2`` (image-centered
  pixel coordinates, ``E_i = h_j × h_k``, oriented by the sign of the determinant) are
  evaluated at pixel centers inside the face's pixel bounding box as
  ``(E_i1·y + E_i2) + E_i0·x``; a pixel is covered iff all three are ≥ 0, so a center on a
  shared edge is covered by both faces (exactly negated values) and the depth test picks one;
- the inverse view depth is the plane ``ΣE_i/|det|`` = P evaluated at the pixel center as
  ``(P_0·x + P_1·y) + P_2``, then tested against [1/far, 1/near]; the nearest face wins,
  compared in float32, ties to the lower face index;
- a row of a face's box is tested :data:`LANES` columns at a time, branch-free (vector
  instructions); rows of boxes wider than two chunks are first narrowed to the columns the
  three edge lines allow, widened by a margin above the rounding error of the edge test,
  which then decides per pixel (each test is monotone along the row, so no covered pixel is
  skipped);
- faces that straddle the eye plane get the whole screen as their box (pixels are still
  tested exactly), faces entirely nearer than ``near`` or farther than ``far``, degenerate
  faces (zero determinant) and faces with non-finite coefficients are dropped; with culling
  on, so are faces in front of the eye that wind clockwise in the image (det > 0).

The kernels are serial; :class:`RenderPass` runs its two kernels, which release the GIL, on
contiguous ranges of views in threads of its own (:func:`view_ranges`). numba's ``prange``
is not used: with its default OpenMP threading layer every parallel region next to
PyTorch's own OpenMP cost about 30 ms of CPU and wall time per call on the development
machine (2 cores, torch at one thread), five times a whole 128² render; the workqueue layer
avoids that, but it is process-wide configuration. Serial kernels also compile in about
half the time. Kernels are compiled once per machine
and dtype into numba's cache (``cache=True``); the kernels inline helpers of other modules
of the package, so :mod:`._cache` stamps every kernel's cache with all of the package's
files (numba on its own follows only the file of the function).
"""

# ruff: noqa: E402
from __future__ import annotations

from . import _cache

_cache.install()  # before the first cached kernel is decorated

from .antialias import (
    FAR_EDGE,
    MARK_MARGIN,
    antialias_apply,
    antialias_backward,
    edge_topology,
    silhouette_pairs,
)
from .backward import FACE_SUMS
from .common import (
    BACK,
    DEPTH_RING_MASK,
    DEPTH_RING_ROWS,
    FRONT,
    LANES,
    PAIRS_AHEAD,
    ROWS_PER_BAND,
    RUNS_AHEAD,
    SETUP_CHUNK,
    SETUP_ROWS,
    SHADE_LANES,
    TILE,
)
from .depth import column_centers, zbuffer
from .functions import (
    Antialias,
    Barycentrics,
    Composite,
    GeometryImage,
    PixelCoordinates,
    RenderPass,
    Shade,
    VertexNormals,
    interpolate_values,
    view_ranges,
)
from .shading import SHADE_MODES

__all__ = [
    "BACK",
    "DEPTH_RING_MASK",
    "DEPTH_RING_ROWS",
    "FACE_SUMS",
    "FAR_EDGE",
    "FRONT",
    "LANES",
    "MARK_MARGIN",
    "PAIRS_AHEAD",
    "ROWS_PER_BAND",
    "RUNS_AHEAD",
    "SETUP_CHUNK",
    "SETUP_ROWS",
    "SHADE_LANES",
    "SHADE_MODES",
    "TILE",
    "Antialias",
    "Barycentrics",
    "Composite",
    "GeometryImage",
    "PixelCoordinates",
    "RenderPass",
    "Shade",
    "VertexNormals",
    "antialias_apply",
    "antialias_backward",
    "column_centers",
    "edge_topology",
    "interpolate_values",
    "silhouette_pairs",
    "view_ranges",
    "zbuffer",
]
