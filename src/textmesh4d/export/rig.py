"""Skinning decomposition: a 4D mesh as a rig of bones (SSDR, through Dem Bones).

A fixed-topology sequence of L frames (L,V,3) over a rest mesh (V,3) is approximated by
linear blend skinning (:func:`~textmesh4d.geometry.skinning.linear_blend_skinning`)::

    frame_i[v] ≈ Σ_b w[v, b] · (R[i, b] · rest[v] + t[i, b])

with B rigid bones (a rotation and a translation per bone and frame) and per-vertex
weights that are nonnegative, sum to 1 and have at most K nonzeros. The solver is
Electronic Arts' Dem Bones (``py-dem-bones``, the ``rig`` extra): smooth skinning
decomposition with rigid bones, alternating bone transforms and sparse convex weights.

Its bones start from a clustering of the vertices (k-means on each vertex's displacement
over the frames plus its rest position, from a farthest-point start), each vertex bound
rigidly to its cluster: on rigidly articulated meshes Dem Bones' own cluster splitting
can stop at a single bone. After the solve, weights are pruned to the K largest per
vertex and renormalized, bones left with no weight are dropped, and the rig is evaluated
again with the shared LBS kernel: :attr:`Rig.frames` is exactly what the exporters
encode, and :class:`RigError` measures it against the input frames, relative to the
diagonal of the bounding box of all input frames.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from textmesh4d.config import param, validate
from textmesh4d.errors import ExportError
from textmesh4d.export.clips import MeshClips
from textmesh4d.export.sequence import MeshSequence
from textmesh4d.fileio import write_json
from textmesh4d.geometry.skinning import linear_blend_skinning

_PRUNE = 1e-8
"""Weights below this (after Dem Bones' solve) are dropped before renormalizing."""
_KMEANS_ITERS = 30


@dataclass
class RigConfig:
    """Skinning decomposition of a 4D mesh into bones (``textmesh4d rig``, ``export.rig``)."""

    bones: int = param(16, ge=1, le=256)
    """Bones to solve for (16-32 suit a character; fewer are kept when some end up unused,
    and never more than the mesh has vertices)."""
    max_influences: int = param(4, ge=1, le=8)
    """Bones per vertex at most (4 is what real-time engines and three.js skin with)."""
    iterations: int = param(30, ge=1, le=1000)
    """Dem Bones' global iterations (bone transforms, then weights, per iteration)."""
    weight_smoothness: float = param(1e-4, ge=0.0)
    """Dem Bones' Laplacian smoothness of the weights over the mesh (``weightsSmooth``)."""
    threads: int = param(0, ge=0)
    """OpenMP threads of the solver (0: leave its setting as it is: one per core, or
    ``OMP_NUM_THREADS``, unless an earlier rig in the process set it). On a busy machine 1
    can be faster than the default."""


@dataclass
class RigError:
    """How far the rig's skinned frames are from the input frames."""

    diagonal: float
    """Diagonal of the bounding box of all input frames (the unit of the relative errors)."""
    rmse: float
    """Root mean square vertex distance over all frames, divided by ``diagonal``."""
    max: float
    """Largest vertex distance over all frames, divided by ``diagonal``."""
    rmse_per_frame: list[float] = field(default_factory=list)
    """Per frame: RMS vertex distance / ``diagonal``."""
    max_per_frame: list[float] = field(default_factory=list)
    """Per frame: largest vertex distance / ``diagonal``."""


@dataclass
class Rig:
    """B rigid bones, sparse per-vertex weights, and the frames they skin the rest mesh to.

    Coordinates are those of the input (exporters pass user units minus the
    normalization offset, :meth:`MeshSequence.frame_positions`).
    """

    rest: Tensor
    """(V,3) float64 rest (bind-pose) vertices."""
    weights: Tensor
    """(V,B) float64 weights: nonnegative, at most ``max_influences`` nonzeros a row, rows sum to 1."""
    rotations: Tensor
    """(L,B,3,3) float64 rotation of each bone at each frame (acting on rest positions)."""
    translations: Tensor
    """(L,B,3) float64 translation of each bone at each frame."""
    frames: Tensor
    """(L,V,3) float64 skinned frames: ``linear_blend_skinning(rest, weights, rotations, translations)``."""
    error: RigError
    """Reconstruction error of :attr:`frames` against the input frames."""
    config: RigConfig
    """The settings the rig was solved with."""
    seconds: float = 0.0
    """Wall time of the decomposition (clustering, solve, pruning, evaluation)."""
    clip_frames: dict[str, int] = field(default_factory=dict)
    """Clip name → its frame count, in order, for a rig of several clips
    (:func:`rig_clips`): the rig's frames are every clip's, one after the other. Empty
    for a rig of one sequence."""

    @property
    def num_bones(self) -> int:
        return int(self.weights.shape[1])

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def max_influences(self) -> int:
        """Largest number of nonzero weights of any vertex."""
        return int((self.weights > 0).sum(1).max())

    def bind_positions(self) -> np.ndarray:
        """(B,3) float64 a point for each bone: the weighted mean of the rest vertices it moves.

        Exporters put the bone's joint there in the bind pose (any point would skin the
        same; this one shows the bones where they act).
        """
        w = self.weights.numpy()
        return (w.T @ self.rest.numpy()) / np.maximum(w.sum(0), 1e-30)[:, None]

    def influences(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """(V,count) int64 bone indices and (V,count) float64 weights, largest first (zeros pad)."""
        w = self.weights.numpy()
        order = np.argsort(-w, axis=1, kind="stable")[:, :count]
        weights = np.take_along_axis(w, order, 1)
        order = np.where(weights > 0, order, 0)
        if order.shape[1] < count:
            pad = count - order.shape[1]
            order = np.pad(order, ((0, 0), (0, pad)))
            weights = np.pad(weights, ((0, 0), (0, pad)))
        return order, weights

    def clip_errors(self) -> dict[str, dict]:
        """Clip name → its ``frames``, ``rmse`` and ``max`` (relative to the diagonal of all
        clips' frames, :attr:`RigError.diagonal`); empty for a rig of one sequence."""
        out, start = {}, 0
        rmse, worst = self.error.rmse_per_frame, self.error.max_per_frame
        for name, length in self.clip_frames.items():
            part = slice(start, start + length)
            out[name] = {
                "frames": length,
                "rmse": math.sqrt(sum(x * x for x in rmse[part]) / length),
                "max": max(worst[part]),
            }
            start += length
        return out

    def summary(self) -> dict:
        """The rig's sizes and errors as a JSON-ready dict (what ``rig.json`` holds)."""
        from textmesh4d.config import to_dict

        return {
            "bones": self.num_bones,
            "bones_requested": self.config.bones,
            "max_influences": self.max_influences,
            "frames": self.num_frames,
            "vertices": int(self.rest.shape[0]),
            "seconds": self.seconds,
            "error": to_dict(self.error),
            "config": to_dict(self.config),
        } | ({"clips": self.clip_errors()} if self.clip_frames else {})


def decompose(
    rest: Tensor,
    frames: Tensor,
    faces: Tensor,
    config: RigConfig | None = None,
    *,
    progress: bool = False,
) -> Rig:
    """Solve a rig of at most ``config.bones`` bones that skins ``rest`` to ``frames``.

    Args:
        rest: (V,3) rest (bind-pose) vertices.
        frames: (L,V,3) vertices of each frame, same vertex order, L >= 2.
        faces: (F,3) triangles (Dem Bones smooths the weights over the mesh's edges).
        config: bones, influences, iterations (:class:`RigConfig`).
        progress: show progress bars over the solver's iterations and the frames.

    Returns:
        A :class:`Rig` on the CPU in float64, with its error against ``frames``.

    Raises:
        ExportError: frames whose vertex count differs from ``rest``, a single frame,
            non-finite positions, or a solver failure. ConfigError: settings out of range.
    """
    config = config or RigConfig()
    validate(config)
    start = time.perf_counter()
    rest_np, frames_np, faces_np = _check_inputs(rest, frames, faces)
    num_bones = min(config.bones, len(rest_np))
    influences = min(config.max_influences, num_bones)
    labels = _cluster(rest_np, frames_np, num_bones)
    weights, transforms = _solve(rest_np, frames_np, faces_np, labels, influences, config, progress)
    weights = _prune(weights, influences)
    used = weights.max(0) > 0
    weights, transforms = weights[:, used], transforms[:, used]
    rotations = torch.from_numpy(_nearest_rotations(transforms[..., :3, :3]))
    translations = torch.from_numpy(np.ascontiguousarray(transforms[..., :3, 3]))
    rest_t, weights_t = torch.from_numpy(rest_np), torch.from_numpy(weights)
    skinned = torch.stack(
        [
            linear_blend_skinning(rest_t, weights_t, rotations[i], translations[i])
            for i in tqdm(
                range(len(frames_np)), desc="rig frames", leave=False, disable=not progress
            )
        ]
    )
    error = _error(skinned.numpy(), frames_np)
    return Rig(
        rest_t,
        weights_t,
        rotations,
        translations,
        skinned,
        error,
        config,
        time.perf_counter() - start,
    )


def rig_sequence(
    sequence: MeshSequence, config: RigConfig | None = None, *, progress: bool = False
) -> Rig:
    """:func:`decompose` a :class:`MeshSequence`: its canonical mesh is the rest pose.

    The rig is in the sequence's user units minus :meth:`MeshSequence.offset` (what the
    exporters write, with the offset added back as the files' root translation).
    """
    rest = torch.from_numpy(sequence.canonical_positions())
    frames = torch.from_numpy(np.stack(list(sequence.iter_frames())))
    return decompose(rest, frames, sequence.mesh.faces, config, progress=progress)


def rig_clips(clips: MeshClips, config: RigConfig | None = None, *, progress: bool = False) -> Rig:
    """One rig for every clip of ``clips``: :func:`decompose` over all their frames together
    (one skeleton, one skin), with :attr:`Rig.clip_frames` set so the error is reported
    per clip (:meth:`Rig.clip_errors`). A set of one clip is :func:`rig_sequence` of it."""
    if clips.single:
        return rig_sequence(clips.first, config, progress=progress)
    first = clips.first
    rest = torch.from_numpy(first.canonical_positions())
    frames = torch.from_numpy(
        np.stack([p for seq in clips.clips.values() for p in seq.iter_frames()])
    )
    rig = decompose(rest, frames, first.mesh.faces, config, progress=progress)
    rig.clip_frames = {name: seq.num_frames for name, seq in clips.items()}
    return rig


def write_rig_json(rig: Rig, path: str | Path, outputs: dict | None = None) -> Path:
    """Write :meth:`Rig.summary` (and the files written from it) as JSON at ``path`` (atomic)."""
    data = rig.summary()
    if outputs:
        data["outputs"] = {k: str(v) for k, v in outputs.items()}
    return write_json(path, data)


def _check_inputs(rest: Tensor, frames: Tensor, faces: Tensor):
    rest_np = np.asarray(torch.as_tensor(rest).detach().cpu().double().numpy())
    frames_np = np.asarray(torch.as_tensor(frames).detach().cpu().double().numpy())
    faces_np = np.asarray(torch.as_tensor(faces).detach().cpu().numpy()).astype(np.int64)
    if rest_np.ndim != 2 or rest_np.shape[1] != 3 or len(rest_np) < 3:
        raise ExportError(f"a rig needs rest vertices (V,3) with V >= 3, got {rest_np.shape}")
    v = len(rest_np)
    if frames_np.ndim != 3 or frames_np.shape[2] != 3:
        raise ExportError(f"frames must be (L,V,3), got {frames_np.shape}")
    if frames_np.shape[1] != v:
        raise ExportError(
            f"frames have {frames_np.shape[1]} vertices, the rest mesh {v}: "
            "a rig needs frames that share the rest mesh's topology"
        )
    if len(frames_np) < 2:
        raise ExportError(
            f"a rig needs at least 2 frames of motion, got {len(frames_np)} "
            "(a single frame has no motion to decompose)"
        )
    if not (np.isfinite(rest_np).all() and np.isfinite(frames_np).all()):
        raise ExportError("rest or frames contain NaN or infinite positions")
    if faces_np.ndim != 2 or faces_np.shape[1] != 3 or len(faces_np) == 0:
        raise ExportError(f"a rig needs triangles (F,3), got {faces_np.shape}")
    if faces_np.min() < 0 or faces_np.max() >= v:
        raise ExportError(f"faces index outside 0..{v - 1}")
    return rest_np, frames_np, faces_np


def _cluster(rest: np.ndarray, frames: np.ndarray, k: int) -> np.ndarray:
    """(V,) int64 k-means labels of the vertices' displacements over time and rest positions.

    Features: the displacement of each frame from the rest (3L values) and the rest position
    scaled by sqrt(L)/2 (so that parts moving alike but far apart form separate clusters).
    Centers start from farthest-point sampling beginning with the vertex farthest from the
    mean; deterministic.
    """
    length = len(frames)
    disp = (frames - rest[None]).transpose(1, 0, 2).reshape(len(rest), -1)
    x = np.concatenate([disp, 0.5 * math.sqrt(length) * rest], 1)
    x = x - x.mean(0)
    sq = (x * x).sum(1)
    centers = [int(np.argmax(sq))]
    dist = ((x - x[centers[0]]) ** 2).sum(1)
    for _ in range(1, k):
        nxt = int(np.argmax(dist))
        if dist[nxt] <= 0:
            break  # fewer distinct vertices than clusters
        centers.append(nxt)
        dist = np.minimum(dist, ((x - x[nxt]) ** 2).sum(1))
    c = x[centers]
    labels = np.zeros(len(x), np.int64)
    for it in range(_KMEANS_ITERS):
        d = sq[:, None] - 2.0 * x @ c.T + (c * c).sum(1)[None]
        new = d.argmin(1)
        if it > 0 and np.array_equal(new, labels):
            break
        labels = new
        for j in range(len(c)):
            members = labels == j
            if members.any():
                c[j] = x[members].mean(0)
    _, labels = np.unique(labels, return_inverse=True)  # empty clusters dropped
    return labels.astype(np.int64)


def _solve(rest, frames, faces, labels, influences, config, progress=False):
    """Dem Bones from rigid one-cluster-per-bone weights: (V,B) weights, (L,B,4,4) transforms."""
    try:
        from py_dem_bones.portable import _prepare_solver, _read_skinning_result
    except ImportError:
        raise ExportError("the rig needs py-dem-bones: pip install 'textmesh4d[rig]'") from None
    num_bones = int(labels.max()) + 1
    if config.threads:
        _set_solver_threads(config.threads)
    try:
        solver = _prepare_solver(
            rest,
            frames,
            num_bones,
            faces=faces if num_bones > 1 else None,
            max_influences=influences,
            iterations=config.iterations,
        )
        solver.weightsSmooth = float(config.weight_smoothness)
        init = np.zeros((num_bones, len(rest)))
        init[labels, np.arange(len(rest))] = 1.0
        solver.set_weights(init)
        # Dem Bones' compute(), one iteration at a time: transforms, then weights
        solver.init()
        for _ in tqdm(range(config.iterations), desc="rig", leave=False, disable=not progress):
            solver.computeTranformations()
            solver.computeWeights()
        result = _read_skinning_result(solver)
    except (ValueError, RuntimeError) as exc:
        raise ExportError(f"skinning decomposition failed ({exc})") from None
    return result.weights.T.copy(), result.transforms


def _set_solver_threads(n: int) -> None:
    """Set the OpenMP thread count of the libgomp copy Dem Bones ships (not torch's)."""
    import ctypes
    from pathlib import Path

    import py_dem_bones

    libs = Path(py_dem_bones.__file__).parent.parent / "py_dem_bones.libs"
    for lib in sorted(libs.glob("libgomp*.so*")):
        ctypes.CDLL(str(lib)).omp_set_num_threads(int(n))


def _prune(weights: np.ndarray, k: int) -> np.ndarray:
    """(V,B) weights with only the ``k`` largest of each row kept, tiny ones dropped, rows summing to 1."""
    w = np.clip(weights, 0.0, None)
    if w.shape[1] > k:
        cut = np.argpartition(-w, k - 1, axis=1)[:, k:]
        np.put_along_axis(w, cut, 0.0, axis=1)
    w[w < _PRUNE] = 0.0
    total = w.sum(1, keepdims=True)
    empty = total[:, 0] <= 0
    if empty.any():  # a vertex left with no weight follows its largest original bone
        w[empty, np.argmax(weights[empty], axis=1)] = 1.0
        total = w.sum(1, keepdims=True)
    return w / total


def _nearest_rotations(m: np.ndarray) -> np.ndarray:
    """(...,3,3) the rotation nearest each matrix (Dem Bones' are rotations up to rounding)."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, 2] *= d[..., None]
    return u @ vt


def _error(skinned: np.ndarray, frames: np.ndarray) -> RigError:
    pts = frames.reshape(-1, 3)
    diagonal = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    scale = diagonal if diagonal > 0 else 1.0
    dist = np.linalg.norm(skinned - frames, axis=-1)  # (L,V)
    per_rmse = np.sqrt((dist**2).mean(1)) / scale
    per_max = dist.max(1) / scale
    return RigError(
        diagonal,
        float(np.sqrt((dist**2).mean()) / scale),
        float(dist.max() / scale),
        [float(x) for x in per_rmse],
        [float(x) for x in per_max],
    )
