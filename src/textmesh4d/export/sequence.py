"""A 4D mesh as the exporters see it: one canonical mesh and its per-frame positions."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from textmesh4d.errors import ExportError
from textmesh4d.geometry.mesh import Mesh


@dataclass
class MeshSequence:
    """L frames of one mesh: faces, UVs, texture and vertex colors fixed, vertices moving.

    Positions are in the mesh's own (possibly normalized) units; writers apply
    ``mesh.normalization.undo`` so that files come back in the user's units, and readers
    return sequences in those units with no normalization.
    """

    mesh: Mesh
    """The canonical mesh: welded vertices (V,3), faces (F,3), face-varying UVs, texture."""
    frames: Tensor
    """(L,V,3) float vertex positions of each frame, in the mesh's units."""
    fps: float = 24.0
    """Playback rate: frame i is shown at time i / fps seconds."""
    normals: Tensor | None = None
    """(L,V,3) float per-frame vertex normals, or None (viewers then compute their own)."""
    loop: bool = False
    """The clip is a cycle: frame L−1 leads back into frame 0, and frame L−1 is not a repeat
    of frame 0. Writers end the animation with frame 0 repeated at time L / fps (glTF
    keyframes, USD time samples), so players loop without a hitch; readers drop that
    repeated key and set ``loop`` again."""

    def __post_init__(self) -> None:
        mesh = self.mesh
        v = _check_shape("mesh.vertices", mesh.vertices, (None, 3), float)[0]
        f = _check_shape("mesh.faces", mesh.faces, (None, 3), int)[0]
        if v == 0 or f == 0:
            raise ExportError(f"a sequence needs a non-empty mesh, got {v} vertices and {f} faces")
        if int(mesh.faces.min()) < 0 or int(mesh.faces.max()) >= v:
            raise ExportError(f"mesh.faces index outside 0..{v - 1}")
        if (mesh.uvs is None) != (mesh.uv_faces is None):
            raise ExportError("mesh.uvs and mesh.uv_faces must be given together")
        if mesh.uvs is not None:
            t = _check_shape("mesh.uvs", mesh.uvs, (None, 2), float)[0]
            _check_shape("mesh.uv_faces", mesh.uv_faces, (f, 3), int)
            if int(mesh.uv_faces.min()) < 0 or int(mesh.uv_faces.max()) >= t:
                raise ExportError(f"mesh.uv_faces index outside 0..{t - 1}")
        if mesh.texture is not None:
            _check_shape("mesh.texture", mesh.texture, (None, None, 3), float)
        if mesh.vertex_colors is not None:
            _check_shape("mesh.vertex_colors", mesh.vertex_colors, (v, 3), float)
        length = _check_shape("frames", self.frames, (None, v, 3), float)[0]
        if length == 0:
            raise ExportError("a sequence needs at least one frame")
        if not bool(torch.isfinite(self.frames).all()):
            raise ExportError("frames contain NaN or infinite positions")
        if self.normals is not None:
            _check_shape("normals", self.normals, (length, v, 3), float)
        try:
            fps = float(self.fps)  # numpy and tensor scalars too
        except (TypeError, ValueError):
            fps = math.nan
        if isinstance(self.fps, bool) or not (math.isfinite(fps) and fps > 0):
            raise ExportError(f"fps must be a positive number, got {self.fps!r}")
        self.fps = fps
        if not isinstance(self.loop, (bool, np.bool_)):
            raise ExportError(f"loop must be True or False, got {self.loop!r}")
        self.loop = bool(self.loop)

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def num_vertices(self) -> int:
        return int(self.frames.shape[1])

    @property
    def duration(self) -> float:
        """Seconds from the first keyframe to the last: (L − 1) / fps, and L / fps for a loop."""
        return (self.num_keys - 1) / self.fps

    @property
    def num_keys(self) -> int:
        """Keyframes (time samples) the writers store: L, and L + 1 for a loop (frame 0 again)."""
        return self.num_frames + int(self.loop)

    def key_frame(self, k: int) -> int:
        """The frame shown at keyframe ``k`` (``k`` mod L: the last key of a loop is frame 0)."""
        return k % self.num_frames

    def key_times(self) -> np.ndarray:
        """(num_keys,) float64 keyframe times in seconds: k / fps."""
        return np.arange(self.num_keys, dtype=np.float64) / self.fps

    def offset(self) -> np.ndarray:
        """(3,) float64: the user-unit translation of the normalization (zeros without one).

        Writers store positions relative to it and the offset itself in double precision
        (a node or prim translation), so float32 files keep their precision far from the
        origin.
        """
        norm = self.mesh.normalization
        if norm is None:
            return np.zeros(3)
        return norm.offset.detach().cpu().double().numpy().reshape(3)

    def _centered(self, points: Tensor) -> np.ndarray:
        points = points.detach().cpu().double().numpy()
        norm = self.mesh.normalization
        return points if norm is None else points / float(norm.scale)

    def canonical_positions(self) -> np.ndarray:
        """(V,3) float64 canonical vertices in user units, minus :meth:`offset`."""
        return self._centered(self.mesh.vertices)

    def frame_positions(self, i: int) -> np.ndarray:
        """(V,3) float64 vertices of frame ``i`` in user units, minus :meth:`offset`.

        One frame at a time, so writers hold at most one frame of converted data.
        """
        return self._centered(self.frames[i])

    def iter_frames(self) -> Iterator[np.ndarray]:
        """Each frame's :meth:`frame_positions`, in order."""
        for i in range(self.num_frames):
            yield self.frame_positions(i)

    def frame_normals(self, i: int) -> np.ndarray | None:
        """(V,3) float64 unit normals of frame ``i`` (a similarity leaves normals as they are)."""
        if self.normals is None:
            return None
        n = self.normals[i].detach().cpu().double().numpy()
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)

    def world_frames(self) -> Tensor:
        """(L,V,3) float64 positions in user units (a full copy: for tests and small data)."""
        offset = torch.from_numpy(self.offset())
        return torch.stack([torch.from_numpy(p) for p in self.iter_frames()]) + offset

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(3,), (3,) float64 lower and upper corners of all frames, in user units."""
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for p in self.iter_frames():
            lo, hi = np.minimum(lo, p.min(0)), np.maximum(hi, p.max(0))
        return lo + self.offset(), hi + self.offset()


def _check_shape(name: str, t, shape: tuple, kind: type) -> tuple[int, ...]:
    """Raise ExportError unless ``t`` is a tensor of ``shape`` (None = any) and ``kind``."""
    if not isinstance(t, Tensor):
        raise ExportError(f"{name} must be a torch tensor, got {type(t).__name__}")
    ok = t.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, t.shape))
    if not ok:
        want = "(" + ",".join("*" if s is None else str(s) for s in shape) + ")"
        raise ExportError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    if kind is float and not t.is_floating_point():
        raise ExportError(f"{name} must be a floating-point tensor, got {t.dtype}")
    if kind is int and (t.is_floating_point() or t.is_complex() or t.dtype == torch.bool):
        raise ExportError(f"{name} must be an integer tensor, got {t.dtype}")
    return tuple(t.shape)


def texture_to_png(texture: Tensor) -> bytes:
    """PNG bytes of an (H,W,3) float texture in [0,1] (row 0 at the top, as PNG stores it)."""
    import io

    from PIL import Image

    pixels = (texture.detach().cpu().float().clamp(0, 1) * 255.0).round().to(torch.uint8).numpy()
    buf = io.BytesIO()
    Image.fromarray(pixels, "RGB").save(buf, format="PNG")
    return buf.getvalue()


def texture_from_png(data: bytes, source: str = "texture") -> Tensor:
    """(H,W,3) float32 texture in [0,1] from image bytes; ExportError when they do not decode."""
    import io

    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as img:
            pixels = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise ExportError(f"{source}: cannot decode the texture image ({exc})") from None
    return torch.from_numpy(pixels)
