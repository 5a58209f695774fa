"""Quality metrics of a mesh sequence against its canonical mesh and, optionally, a ground truth.

A sequence is ``frames: (L,V,3)`` over the faces ``(F,3)`` of the canonical mesh
``(V,3)``. Metrics are for evaluation, not for optimization: they run without autograd,
in float64, and return Python floats (per-frame lists and their means) through
:func:`sequence_metrics`, ready for JSON.

Definitions
-----------
- Chamfer distance: ``mean_a min_b ‖a − b‖² + mean_b min_a ‖a − b‖²`` — squared
  distances, the two directions summed (a translated copy of a well-spread set, by ``d``
  small against the point spacing, gives ``2‖d‖²``). Nearest neighbours by a k-d tree
  (SciPy, on the CPU): exact, O(N log N) time and O(N) memory.
- Edge-length distortion: mean over edges of ``|ℓ/ℓ_s − 1|``; face-area distortion: mean
  over faces of ``|A/A_s − 1|`` (edges and faces that are degenerate on the canonical
  mesh are left out).
- Flipped-face fraction: the best rigid motion (Kabsch, proper rotation, uniform vertex
  weights) takes the canonical mesh onto the frame; a face is flipped when its normal
  and the rotated canonical normal point apart (dot < 0). Faces that collapse to zero
  area have no normal and do not count as flipped.
- Self-intersecting face fraction: faces that intersect a face they share no vertex with
  (see :func:`self_intersecting_faces`).
- ARAP energy: :class:`~textmesh4d.geometry.regularizers.ArapRegularizer` per frame, and
  the same divided by ``Σ_j Σ_k w_jk ‖e_s‖²`` (dimensionless: a uniform scale ``s``
  gives ``(s − 1)²``).
- Temporal jitter: for each interior frame, the mean over vertices of the acceleration
  ``‖v_{i+1} − 2 v_i + v_{i−1}‖`` (L − 2 values).
- Volume ratio: signed volume (divergence theorem) of each frame over the canonical one,
  for closed consistently oriented meshes; ``None`` for open ones.
- With a ground-truth sequence of the same topology: per-frame Chamfer distance of surface
  samples and the mean vertex error ``‖v − v_gt‖``; with ground-truth point sets: Chamfer
  distance only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor
from tqdm import tqdm

from textmesh4d.config import param
from textmesh4d.errors import MeshError
from textmesh4d.geometry.operators import face_areas, face_normals, unique_edges
from textmesh4d.geometry.regularizers import ArapRegularizer
from textmesh4d.geometry.sampling import interpolate_points, sample_surface


@dataclass
class MetricsConfig:
    """How :func:`sequence_metrics` evaluates a sequence."""

    num_samples: int = param(20000, ge=1)
    """Surface points per frame for the Chamfer distance."""
    seed: int = param(0, ge=0)
    """Seed of the surface sampling; a frame and its ground truth get the same draw, so
    identical surfaces give a Chamfer distance of exactly 0."""
    self_intersections: bool = True
    """Compute the self-intersecting face fraction (the slowest metric)."""
    intersection_tolerance: float = param(1e-9, ge=0.0)
    """Gap, relative to the bounding-box diagonal, below which two faces count as touching
    (and so as intersecting)."""


# ---------------------------------------------------------------- helpers


def _check_frames(frames: Tensor, canonical: Tensor) -> None:
    if frames.ndim != 3 or frames.shape[1:] != canonical.shape or canonical.shape[-1] != 3:
        raise MeshError(
            f"frames must be (L,V,3) with V = {canonical.shape[0]}, got {tuple(frames.shape)}"
        )
    if frames.shape[0] == 0:
        raise MeshError("the sequence has no frames")


def _as64(x: Tensor) -> Tensor:
    return x.detach().to(torch.float64)


def _floats(values: Tensor) -> list[float]:
    return [float(v) for v in values.cpu().tolist()]


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


# ---------------------------------------------------------------- Chamfer


def chamfer_distance(a: Tensor, b: Tensor) -> float:
    """Symmetric Chamfer distance of point sets ``a: (N,3)`` and ``b: (M,3)``.

    ``mean_a min_b ‖a − b‖² + mean_b min_a ‖a − b‖²`` (squared distances, directions
    summed), computed on the CPU in float64 with k-d trees.
    """
    if a.ndim != 2 or b.ndim != 2 or a.shape[-1] != 3 or b.shape[-1] != 3:
        raise MeshError(
            f"point sets must be (N,3) and (M,3), got {tuple(a.shape)}, {tuple(b.shape)}"
        )
    if a.shape[0] == 0 or b.shape[0] == 0:
        raise MeshError("cannot compare an empty point set")
    pa = a.detach().cpu().double().numpy()
    pb = b.detach().cpu().double().numpy()
    if not (np.isfinite(pa).all() and np.isfinite(pb).all()):
        raise MeshError("point sets contain NaN or Inf")
    to_b, _ = cKDTree(pb).query(pa)
    to_a, _ = cKDTree(pa).query(pb)
    return float(np.mean(to_b**2) + np.mean(to_a**2))


def chamfer_per_frame(points: Sequence[Tensor], targets: Sequence[Tensor]) -> list[float]:
    """:func:`chamfer_distance` of ``points[i]: (N_i,3)`` and ``targets[i]: (M_i,3)``, per frame."""
    if len(points) != len(targets):
        raise MeshError(f"{len(points)} frames of points against {len(targets)} of targets")
    return [chamfer_distance(p, t) for p, t in zip(points, targets)]


# ---------------------------------------------------------------- distortion


def edge_length_distortion(frames: Tensor, canonical: Tensor, faces: Tensor) -> Tensor:
    """Per-frame mean ``|ℓ/ℓ_s − 1|`` over the edges, (L,) float64."""
    _check_frames(frames, canonical)
    edges = unique_edges(faces)
    rest = _as64(canonical)
    rest_len = torch.linalg.vector_norm(rest[edges[:, 0]] - rest[edges[:, 1]], dim=-1)
    keep = rest_len > 0
    if not bool(keep.any()):
        raise MeshError("the canonical mesh has no edge of positive length")
    f = _as64(frames)
    length = torch.linalg.vector_norm(f[:, edges[:, 0]] - f[:, edges[:, 1]], dim=-1)  # (L,E)
    return (length[:, keep] / rest_len[keep] - 1.0).abs().mean(-1)


def face_area_distortion(frames: Tensor, canonical: Tensor, faces: Tensor) -> Tensor:
    """Per-frame mean ``|A/A_s − 1|`` over the faces, (L,) float64."""
    _check_frames(frames, canonical)
    rest_area = face_areas(_as64(canonical), faces)
    keep = rest_area > 0
    if not bool(keep.any()):
        raise MeshError("the canonical mesh has no face of positive area")
    f = _as64(frames)
    p = f[:, faces]  # (L,F,3,3)
    area = 0.5 * torch.linalg.vector_norm(
        torch.linalg.cross(p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 0]), dim=-1
    )
    return (area[:, keep] / rest_area[keep] - 1.0).abs().mean(-1)


# ---------------------------------------------------------------- flips


def rigid_alignment(frames: Tensor, canonical: Tensor) -> tuple[Tensor, Tensor]:
    """Best rigid motion per frame taking ``canonical: (V,3)`` onto ``frames: (L,V,3)``.

    Kabsch with uniform weights and a proper rotation: returns rotations (L,3,3) and
    translations (L,3), float64, minimizing ``Σ_v ‖R c_v + t − x_v‖²``.
    """
    _check_frames(frames, canonical)
    c = _as64(canonical)
    x = _as64(frames)
    c_mean = c.mean(0)
    x_mean = x.mean(1)  # (L,3)
    cov = (c - c_mean).T[None] @ (x - x_mean[:, None])  # (L,3,3) = Σ c xᵀ
    u, _, vh = torch.linalg.svd(cov)
    sign = torch.sign(torch.linalg.det(vh.mT @ u.mT))
    u = torch.cat([u[..., :2], u[..., 2:] * sign[:, None, None]], dim=-1)
    rotations = vh.mT @ u.mT
    translations = x_mean - (rotations @ c_mean[:, None]).squeeze(-1)
    return rotations, translations


def flipped_faces(frames: Tensor, canonical: Tensor, faces: Tensor) -> Tensor:
    """Flipped-face mask (L,F) bool: normal against the rigidly aligned canonical normal."""
    rotations, _ = rigid_alignment(frames, canonical)
    rest_normals = face_normals(_as64(canonical), faces)  # (F,3)
    aligned = rest_normals[None] @ rotations.mT  # (L,F,3)
    normals = torch.stack([face_normals(frame, faces) for frame in _as64(frames)])
    return (normals * aligned).sum(-1) < 0


def flipped_face_fraction(frames: Tensor, canonical: Tensor, faces: Tensor) -> Tensor:
    """Per-frame fraction of flipped faces, (L,) float64 (see :func:`flipped_faces`)."""
    return flipped_faces(frames, canonical, faces).double().mean(-1)


# ---------------------------------------------------------------- self-intersections


def _candidate_pairs(lower: Tensor, upper: Tensor) -> tuple[Tensor, Tensor]:
    """Face pairs (a < b) whose boxes ``lower, upper: (F,3)`` share a cell of a uniform grid.

    The cell is the mean largest box side, doubled until no face covers more than 64 cells
    on average (big faces among small ones); each face is entered in every cell its box
    overlaps, and all pairs within a cell are candidates.
    """
    num_faces = lower.shape[0]
    device = lower.device
    origin = lower.min(0).values
    extent = (upper - lower).amax(-1)
    diagonal = float(torch.linalg.vector_norm(upper.max(0).values - origin))
    cell = max(float(extent.mean()), diagonal * 1e-6, 1e-300)
    while True:
        lo = torch.floor((lower - origin) / cell).long()
        hi = torch.floor((upper - origin) / cell).long()
        span = hi - lo + 1  # (F,3)
        counts = span.prod(-1)
        if int(counts.sum()) <= 64 * num_faces:
            break
        cell *= 2.0
    face = torch.repeat_interleave(torch.arange(num_faces, device=device), counts)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(face.shape[0], device=device) - start[face]
    sx, sy = span[face, 0], span[face, 1]
    offset = torch.stack([local % sx, (local // sx) % sy, local // (sx * sy)], -1)
    cells = lo[face] + offset
    dims = hi.max(0).values + 1
    key = cells[:, 0] + dims[0] * (cells[:, 1] + dims[1] * cells[:, 2])
    order = torch.argsort(key)
    key, face = key[order], face[order]
    _, group = torch.unique_consecutive(key, return_counts=True)
    group_end = torch.repeat_interleave(torch.cumsum(group, 0), group)
    position = torch.arange(key.shape[0], device=device)
    partners = group_end - position - 1  # later entries of the same cell
    left = torch.repeat_interleave(position, partners)
    first = torch.cumsum(partners, 0) - partners
    right = left + 1 + (torch.arange(left.shape[0], device=device) - first[left])
    a, b = face[left], face[right]
    pair = torch.unique(torch.minimum(a, b) * num_faces + torch.maximum(a, b))
    return pair // num_faces, pair % num_faces


def _unit(x: Tensor) -> tuple[Tensor, Tensor]:
    norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    valid = norm[..., 0] > 1e-12
    return x / torch.where(norm > 0, norm, torch.ones_like(norm)), valid


def triangles_intersect(first: Tensor, second: Tensor, tolerance: float = 0.0) -> Tensor:
    """Whether triangle pairs intersect, (P,) bool, for corners ``first, second: (P,3,3)``.

    Separating-axis test over the 17 axes that decide it in every configuration: the two
    normals, the 9 cross products of edges (non-parallel planes) and the 6 in-plane edge
    normals (coplanar triangles). A pair is disjoint when their projections on some axis
    leave a gap wider than ``tolerance``; touching (within ``tolerance``) counts as
    intersecting, coplanar overlap too.
    """
    e1 = torch.roll(first, -1, dims=1) - first  # (P,3,3) edges
    e2 = torch.roll(second, -1, dims=1) - second
    u1, _ = _unit(e1)
    u2, _ = _unit(e2)
    n1 = torch.linalg.cross(u1[:, 0], u1[:, 1])
    n2 = torch.linalg.cross(u2[:, 0], u2[:, 1])
    axes = torch.cat(
        [
            n1[:, None],
            n2[:, None],
            torch.linalg.cross(u1[:, :, None], u2[:, None, :]).reshape(-1, 9, 3),
            torch.linalg.cross(n1[:, None].expand(-1, 3, -1), u1),
            torch.linalg.cross(n1[:, None].expand(-1, 3, -1), u2),
        ],
        dim=1,
    )  # (P,17,3)
    # A (near) zero axis (parallel edges, degenerate triangle) separates nothing; any true
    # unit vector is a valid test direction, however it was computed.
    axes, valid = _unit(axes)
    p1 = axes @ first.mT  # (P,17,3): corners projected on each axis
    p2 = axes @ second.mT
    gap = torch.maximum(p2.amin(-1) - p1.amax(-1), p1.amin(-1) - p2.amax(-1))
    return ~((gap > tolerance) & valid).any(-1)


def self_intersecting_faces(
    vertices: Tensor, faces: Tensor, tolerance: float = 1e-9, chunk: int = 1 << 16
) -> Tensor:
    """Faces (F,) bool of ``vertices: (V,3)`` that intersect a face they share no vertex with.

    Broad phase: a uniform grid over the faces' bounding boxes, then box overlap; narrow
    phase: :func:`triangles_intersect` on chunks of ``chunk`` pairs. Faces sharing a
    vertex are never tested (they always touch). ``tolerance`` is relative to the
    bounding-box diagonal: closer than that counts as intersecting, so coincident vertices
    must be welded first (as :func:`~textmesh4d.geometry.load_mesh` does).
    """
    v = _as64(vertices)
    num_faces = faces.shape[0]
    hit = torch.zeros(num_faces, dtype=torch.bool, device=v.device)
    if num_faces < 2:
        return hit
    corners = v[faces]  # (F,3,3)
    tol = tolerance * float(torch.linalg.vector_norm(v.amax(0) - v.amin(0)))
    # Boxes grown by the tolerance, so that touching faces meet in the broad phase too.
    lower, upper = corners.amin(1) - tol, corners.amax(1) + tol
    a, b = _candidate_pairs(lower, upper)
    overlap = ((lower[a] <= upper[b]) & (lower[b] <= upper[a])).all(-1)
    shared = (faces[a][:, :, None] == faces[b][:, None, :]).any(-1).any(-1)
    keep = overlap & ~shared
    a, b = a[keep], b[keep]
    for s in range(0, a.shape[0], chunk):
        ca, cb = a[s : s + chunk], b[s : s + chunk]
        crossing = triangles_intersect(corners[ca], corners[cb], tol)
        hit[ca[crossing]] = True
        hit[cb[crossing]] = True
    return hit


def self_intersection_fraction(frames: Tensor, faces: Tensor, tolerance: float = 1e-9) -> Tensor:
    """Per-frame fraction of self-intersecting faces of ``frames: (L,V,3)``, (L,) float64."""
    fractions = [
        self_intersecting_faces(frame, faces, tolerance).double().mean()
        for frame in tqdm(frames, desc="self-intersections", leave=False, disable=None)
    ]
    return torch.stack(fractions)


# ---------------------------------------------------------------- motion and volume


def temporal_jitter(frames: Tensor) -> Tensor:
    """Mean vertex acceleration ``‖v_{i+1} − 2 v_i + v_{i−1}‖`` per interior frame, (L−2,)."""
    f = _as64(frames)
    if f.shape[0] < 3:
        return f.new_zeros(0)
    acceleration = f[2:] - 2.0 * f[1:-1] + f[:-2]
    return torch.linalg.vector_norm(acceleration, dim=-1).mean(-1)


def is_closed(faces: Tensor) -> bool:
    """Whether every directed edge has exactly one opposite: closed and consistently oriented."""
    directed = torch.stack([faces, torch.roll(faces, -1, dims=1)], -1).reshape(-1, 2)
    n = int(faces.max()) + 1 if faces.numel() else 0
    key = directed[:, 0] * n + directed[:, 1]
    twin = directed[:, 1] * n + directed[:, 0]
    unique = torch.unique(key).shape[0] == key.shape[0]
    return bool(unique and torch.equal(torch.sort(key).values, torch.sort(twin).values))


def signed_volume(vertices: Tensor, faces: Tensor) -> Tensor:
    """Enclosed signed volume (...) of ``vertices: (..., V, 3)``: ``Σ_f v0 · (v1 × v2) / 6``.

    Positive for outward (counter-clockwise) winding; meaningful for closed meshes.
    """
    p = _as64(vertices)[..., faces, :]  # (..., F, 3, 3)
    cross = torch.linalg.cross(p[..., 1, :], p[..., 2, :])
    return (p[..., 0, :] * cross).sum((-2, -1)) / 6.0


def volume_ratio(frames: Tensor, canonical: Tensor, faces: Tensor) -> Tensor | None:
    """Per-frame volume over canonical volume, (L,) float64; ``None`` for an open mesh."""
    _check_frames(frames, canonical)
    if not is_closed(faces):
        return None
    rest = signed_volume(canonical, faces)
    if float(rest) == 0.0:
        return None
    return signed_volume(frames, faces) / rest


# ---------------------------------------------------------------- everything


def sequence_metrics(
    frames: Tensor,
    canonical_vertices: Tensor,
    faces: Tensor,
    gt_frames: Tensor | None = None,
    *,
    gt_points: Sequence[Tensor] | None = None,
    config: MetricsConfig | None = None,
) -> dict[str, int | float | list[float] | None]:
    """All metrics of ``frames: (L,V,3)`` over ``canonical_vertices: (V,3)``, ``faces: (F,3)``.

    ``gt_frames: (L,V,3)`` a ground-truth sequence of the same topology, or ``gt_points``
    one ground-truth point set (M_i,3) per frame (not both). Each metric ``name`` is a
    per-frame list plus ``name_mean``; metrics that do not apply are ``None``. Values are
    Python numbers (JSON-ready).
    """
    cfg = config or MetricsConfig()
    _check_frames(frames, canonical_vertices)
    if gt_frames is not None and gt_points is not None:
        raise MeshError("give a ground-truth sequence or ground-truth point sets, not both")
    num_frames = frames.shape[0]
    out: dict[str, int | float | list[float] | None] = {
        "num_frames": num_frames,
        "num_vertices": canonical_vertices.shape[0],
        "num_faces": faces.shape[0],
    }

    def put(name: str, values: list[float] | None) -> None:
        out[name] = values
        out[f"{name}_mean"] = _mean(values) if values is not None else None

    with torch.no_grad():
        put("edge_distortion", _floats(edge_length_distortion(frames, canonical_vertices, faces)))
        put("area_distortion", _floats(face_area_distortion(frames, canonical_vertices, faces)))
        put("flipped_fraction", _floats(flipped_face_fraction(frames, canonical_vertices, faces)))
        if cfg.self_intersections:
            fractions = self_intersection_fraction(frames, faces, cfg.intersection_tolerance)
            put("self_intersection_fraction", _floats(fractions))
        arap = ArapRegularizer(_as64(canonical_vertices), faces)
        energy = arap.per_frame(_as64(frames))
        e = arap.rest[arap.edges[:, 0]] - arap.rest[arap.edges[:, 1]]
        scale = float(2.0 * (arap.weights * (e * e).sum(-1)).sum())
        put("arap_energy", _floats(energy))
        put("arap_energy_normalized", _floats(energy / scale) if scale > 0 else None)
        put("jitter", _floats(temporal_jitter(frames)))
        ratio = volume_ratio(frames, canonical_vertices, faces)
        put("volume_ratio", _floats(ratio) if ratio is not None else None)

        if gt_frames is not None or gt_points is not None:
            points = [_surface_samples(frame, faces, cfg) for frame in _as64(frames)]
            if gt_frames is not None:
                _check_frames(gt_frames, canonical_vertices)
                if gt_frames.shape[0] != num_frames:
                    raise MeshError(
                        f"{gt_frames.shape[0]} ground-truth frames for {num_frames} frames"
                    )
                targets = [_surface_samples(frame, faces, cfg) for frame in _as64(gt_frames)]
                error = torch.linalg.vector_norm(_as64(frames) - _as64(gt_frames), dim=-1).mean(-1)
                put("vertex_error", _floats(error))
            else:
                targets = list(gt_points)
            put("chamfer", chamfer_per_frame(points, targets))
    return out


def _surface_samples(vertices: Tensor, faces: Tensor, cfg: MetricsConfig) -> Tensor:
    """``cfg.num_samples`` area-uniform points (N,3) on one frame, with the configured seed."""
    generator = torch.Generator(device=vertices.device).manual_seed(cfg.seed)
    face_index, barycentric = sample_surface(vertices, faces, cfg.num_samples, generator)
    return interpolate_points(vertices, faces, face_index, barycentric)


LOOP_CLOSURE_MIN_FRAMES = 3
"""Frames :func:`loop_closure` needs (with two, the wrap step is the other step)."""


def loop_closure(frames: Tensor) -> dict[str, float | None]:
    """How seamlessly ``frames: (L,V,3)`` (L ≥ 3) loop: the wrap step L−1 → 0 against the others.

    With ``u_i = V_{i+1} − V_i`` (i = 0..L−2) and the wrap step ``u_w = V_0 − V_{L−1}``:

    - ``wrap_displacement``: mean over vertices of ‖u_w‖; ``median_displacement``: the
      median over i of the mean ‖u_i‖; ``displacement_ratio`` their quotient (1 for a
      seamless loop of even speed; a clip that does not loop shows its jump back here);
    - ``wrap_velocity_change``: the mean over the two frames at the seam of the mean
      ‖Δu‖ (‖u_w − u_{L−2}‖ at frame L−1, ‖u_0 − u_w‖ at frame 0);
      ``median_velocity_change``: the median over interior frames of the mean
      ‖u_i − u_{i−1}‖; ``velocity_ratio`` their quotient.

    A ratio is None when its median is 0 (below 1e-12 of the displacements: no motion
    between those frames). Float64.
    """
    if frames.ndim != 3 or frames.shape[-1] != 3 or frames.shape[0] < LOOP_CLOSURE_MIN_FRAMES:
        raise MeshError(f"loop closure needs frames (L,V,3) with L ≥ 3, got {tuple(frames.shape)}")
    x = frames.detach().to(torch.float64)
    steps = x[1:] - x[:-1]  # (L-1,V,3)
    wrap = x[0] - x[-1]  # (V,3)
    norm = lambda d: float(d.norm(dim=-1).mean())  # noqa: E731
    displacement = [norm(d) for d in steps]
    change = [norm(steps[i] - steps[i - 1]) for i in range(1, steps.shape[0])]
    wrap_change = 0.5 * (norm(wrap - steps[-1]) + norm(steps[0] - wrap))
    out: dict[str, float | None] = {
        "wrap_displacement": norm(wrap),
        "median_displacement": float(np.median(displacement)),
        "wrap_velocity_change": wrap_change,
        "median_velocity_change": float(np.median(change)),
    }
    # a median below round-off of the motion's size counts as no motion
    tiny = 1e-12 * max(out["median_displacement"], out["wrap_displacement"])
    ratio = lambda a, b: a / b if b > tiny else None  # noqa: E731
    out["displacement_ratio"] = ratio(out["wrap_displacement"], out["median_displacement"])
    out["velocity_ratio"] = ratio(out["wrap_velocity_change"], out["median_velocity_change"])
    return out


def motion_figures(frames: Tensor, rest: Tensor, faces: Tensor) -> dict[str, Any]:
    """metrics.json's figures of one animation ``frames (L,V,3)`` of the mesh ``rest (V,3)``,
    ``faces (F,3)``: ``geometry`` (:func:`sequence_metrics`) and, from
    LOOP_CLOSURE_MIN_FRAMES frames on, ``loop_closure``."""
    out: dict[str, Any] = {"geometry": sequence_metrics(frames, rest, faces)}
    if frames.shape[0] >= LOOP_CLOSURE_MIN_FRAMES:
        out["loop_closure"] = loop_closure(frames)
    return out
