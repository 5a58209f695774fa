"""From a signed distance field to a clean triangle mesh.

The field is sampled on a regular grid over the cube [−R, R]³, its zero level set is
extracted by marching cubes (PyMCubes or scikit-image), faces are oriented outward
(negative SDF inside), vertices closer than a fraction of a grid cell are welded (marching
cubes makes needle-thin slivers where the surface passes near a grid corner), degenerate
and repeated faces are dropped, small components are removed (optional) and the result is
decimated to a target face count (fast-simplification).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from textmesh4d.config import param
from textmesh4d.errors import MeshError


@dataclass
class MarchingCubesConfig:
    """Isosurface extraction and clean-up."""

    resolution: int = param(256, ge=8, le=1024)
    """Grid samples per side of the bounding cube."""
    backend: Literal["pymcubes", "skimage"] = "pymcubes"
    """Marching-cubes implementation."""
    components: Literal["largest", "all"] = "largest"
    """Keep only the largest connected component (by face count) or all of them."""
    target_faces: int = param(20000, ge=0)
    """Decimate to about this many faces (0: keep every face)."""
    weld_fraction: float = param(0.05, ge=0.0, lt=0.5)
    """Vertices closer than this fraction of a grid cell are merged (removes slivers)."""
    chunk: int = param(262144, ge=1)
    """Points per SDF evaluation while sampling the grid."""


@dataclass
class ExtractionReport:
    """What extraction did, for logs and metrics."""

    raw_vertices: int = 0
    """Vertices straight out of marching cubes."""
    raw_faces: int = 0
    """Faces straight out of marching cubes."""
    welded_vertices: int = 0
    """Vertices merged into a close neighbour."""
    degenerate_faces_removed: int = 0
    """Faces that collapsed or repeated another face."""
    components_found: int = 0
    """Connected components before selection."""
    components_kept: int = 0
    """Connected components kept."""
    faces: int = 0
    """Faces of the final mesh."""


@torch.no_grad()
def sample_sdf_grid(
    sdf: Callable[[Tensor], Tensor],
    resolution: int,
    radius: float,
    *,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    chunk: int = 262144,
) -> Tensor:
    """The field at the (res,res,res) grid of points spanning [−radius, radius]³ (x, y, z index order).

    ``sdf`` maps (N,3) points to (N,) values.
    """
    ticks = torch.linspace(-radius, radius, resolution, device=device, dtype=dtype)
    values = torch.empty(resolution**3, device=device, dtype=dtype)
    for start in range(0, resolution**3, chunk):
        idx = torch.arange(start, min(start + chunk, resolution**3), device=device)
        ix = idx // (resolution * resolution)
        iy = (idx // resolution) % resolution
        iz = idx % resolution
        pts = torch.stack([ticks[ix], ticks[iy], ticks[iz]], -1)
        values[idx] = sdf(pts).reshape(-1).to(dtype)
    return values.reshape(resolution, resolution, resolution)


def _marching_cubes(grid: np.ndarray, backend: str) -> tuple[np.ndarray, np.ndarray]:
    if backend == "skimage":
        from skimage import measure

        v, f, _, _ = measure.marching_cubes(grid, level=0.0)
        return v.astype(np.float64), f.astype(np.int64)
    import mcubes

    v, f = mcubes.marching_cubes(grid, 0.0)
    return v.astype(np.float64), f.astype(np.int64)


def signed_volume(vertices: Tensor, faces: Tensor) -> Tensor:
    """Enclosed volume of a closed mesh (positive when faces wind counter-clockwise outward)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return (a * torch.linalg.cross(b, c, dim=-1)).sum() / 6.0


def face_components(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """(F,) component label of every face (faces sharing a vertex are connected)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    rows = np.repeat(faces[:, 0], 2)
    cols = faces[:, 1:].reshape(-1)
    adj = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(num_vertices, num_vertices))
    _, labels = connected_components(adj, directed=False)
    return labels[faces[:, 0]]


def weld_vertices(
    vertices: np.ndarray, faces: np.ndarray, tolerance: float
) -> tuple[np.ndarray, np.ndarray, int]:
    """Merge vertices closer than ``tolerance`` (transitively) into their mean.

    Returns the new vertices, the faces re-indexed, and how many vertices were merged away.
    """
    if tolerance <= 0 or len(vertices) == 0:
        return vertices, faces, 0
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(vertices).query_pairs(tolerance, output_type="ndarray")
    if len(pairs) == 0:
        return vertices, faces, 0
    n = len(vertices)
    adj = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    count, labels = connected_components(adj, directed=False)
    sums = np.zeros((count, 3))
    np.add.at(sums, labels, vertices)
    sizes = np.bincount(labels, minlength=count)[:, None]
    return sums / sizes, labels[faces], n - count


def drop_degenerate_faces(faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Remove faces that repeat a vertex or repeat another face (in any rotation/orientation)."""
    keep = (
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
    )
    kept = faces[keep]
    _, first = np.unique(np.sort(kept, axis=1), axis=0, return_index=True)
    kept = kept[np.sort(first)]
    return kept, len(faces) - len(kept)


def compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop vertices no face uses and re-index the faces."""
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces]


def decimate(
    vertices: np.ndarray, faces: np.ndarray, target_faces: int
) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation (fast-simplification) down to about ``target_faces`` faces."""
    if target_faces <= 0 or len(faces) <= target_faces:
        return vertices, faces
    import fast_simplification

    reduction = 1.0 - target_faces / len(faces)
    v, f = fast_simplification.simplify(
        vertices.astype(np.float32), faces.astype(np.int64), target_reduction=reduction
    )
    return v.astype(np.float64), f.astype(np.int64)


def extract_mesh(
    sdf: Callable[[Tensor], Tensor],
    radius: float,
    config: MarchingCubesConfig | None = None,
    *,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> tuple[Tensor, Tensor, ExtractionReport]:
    """The cleaned zero level set of ``sdf`` inside [−radius, radius]³.

    Returns vertices (V,3) ``dtype``, faces (F,3) long (counter-clockwise seen from the
    positive side of the field) and a report. Raises MeshError when the field has no zero
    crossing inside the cube.
    """
    cfg = config or MarchingCubesConfig()
    grid = sample_sdf_grid(sdf, cfg.resolution, radius, device=device, dtype=dtype, chunk=cfg.chunk)
    values = grid.double().cpu().numpy()
    if not np.isfinite(values).all():
        raise MeshError("the signed distance field has non-finite values; cannot extract a surface")
    if values.min() >= 0 or values.max() <= 0:
        raise MeshError(
            "the signed distance field has no zero crossing inside the bound; nothing to extract"
        )
    report = ExtractionReport()
    v, f = _marching_cubes(values, cfg.backend)
    report.raw_vertices, report.raw_faces = len(v), len(f)
    cell = 2.0 * radius / (cfg.resolution - 1)
    v = v * cell - radius
    v, f, report.welded_vertices = weld_vertices(v, f, cfg.weld_fraction * cell)
    f, report.degenerate_faces_removed = drop_degenerate_faces(f)
    if len(f) == 0:
        raise MeshError("marching cubes produced no faces")
    labels = face_components(f, len(v))
    report.components_found = int(labels.max()) + 1
    if cfg.components == "largest" and report.components_found > 1:
        counts = np.bincount(labels)
        f = f[labels == counts.argmax()]
        report.components_kept = 1
    else:
        report.components_kept = report.components_found
    v, f = compact(v, f)
    v, f = decimate(v, f, cfg.target_faces)
    f, dropped = drop_degenerate_faces(f)
    report.degenerate_faces_removed += dropped
    v, f = compact(v, f)
    vertices = torch.from_numpy(v).to(device=device, dtype=dtype)
    faces = torch.from_numpy(np.ascontiguousarray(f)).to(device=device)
    # the backends wind faces by their own convention: make normals point up the field
    # (out of the negative inside), judged by the field itself on both sides of each face
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    centers = (a + b + c) / 3.0
    normals = torch.nn.functional.normalize(torch.linalg.cross(b - a, c - a, dim=-1), dim=-1)
    with torch.no_grad():
        step = 0.5 * cell
        rise = sdf(centers + step * normals).reshape(-1) - sdf(centers - step * normals).reshape(-1)
    if rise.sum() < 0:
        faces = faces[:, [0, 2, 1]]
    if len(faces) < 4:
        warnings.warn(f"extracted surface has only {len(faces)} faces", stacklevel=2)
    report.faces = int(len(faces))
    return vertices, faces, report
