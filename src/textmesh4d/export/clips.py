"""Several named clips of one character: :class:`MeshClips`, an ordered set of
:class:`~textmesh4d.export.sequence.MeshSequence` sharing one canonical mesh.

An idle, a walk and a jump of one mesh are one asset: one GLB with one named animation per
clip, one rig for all of them. Writers take a :class:`MeshClips` wherever they take a
sequence; a set of one clip writes exactly what that clip alone writes.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np
import torch

from textmesh4d.errors import ExportError
from textmesh4d.export.sequence import MeshSequence

DEFAULT_CLIP = "animation"
"""The name of the one clip of a single-prompt run (and of a file's unnamed animation)."""
CLIP_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
"""What a clip name may be: it names files (``animation_<clip>.usd``), glTF animations and
USD prims, so letters, digits and ``_``, not starting with a digit."""
RESERVED_CLIP_NAMES = ("skel", "skinned", "rig", "texture", "sheet", "obj")
"""Names that would collide with the suffixes of the shared files (``animation_skel.usd``…)."""


def check_clip_name(name: object) -> str:
    """``name`` if it is a valid clip name, else ExportError with a one-line reason."""
    if not isinstance(name, str) or not name:
        raise ExportError(f"a clip needs a non-empty name, got {name!r}")
    if not CLIP_NAME.fullmatch(name):
        raise ExportError(
            f"clip name {name!r}: use letters, digits and _, not starting with a digit"
        )
    if name.lower() in RESERVED_CLIP_NAMES:
        raise ExportError(
            f"clip name {name!r} is reserved (it names shared files); "
            f"avoid {', '.join(RESERVED_CLIP_NAMES)}"
        )
    return name


def check_clip_names(names: list[str]) -> list[str]:
    """``names`` if each is valid and none repeats (ignoring case: file systems may), else
    ExportError naming the first problem."""
    seen: dict[str, str] = {}
    for name in names:
        check_clip_name(name)
        if name.lower() in seen:
            raise ExportError(f"clip name {name!r} is used twice (as {seen[name.lower()]!r})")
        seen[name.lower()] = name
    return names


def same_mesh(a, b) -> bool:
    """Whether two :class:`~textmesh4d.geometry.mesh_core.Mesh` have the same vertices,
    faces, UVs, texture, colors and normalization (the canonical mesh clips share)."""
    if a is b:
        return True

    def eq(x, y) -> bool:
        if x is None or y is None:
            return x is None and y is None
        return x.shape == y.shape and bool(torch.equal(x.detach().cpu(), y.detach().cpu()))

    tensors = ("vertices", "faces", "uvs", "uv_faces", "texture", "vertex_colors")
    if not all(eq(getattr(a, k), getattr(b, k)) for k in tensors):
        return False
    na, nb = a.normalization, b.normalization
    if na is None or nb is None:
        return na is None and nb is None
    return float(na.scale) == float(nb.scale) and eq(na.offset.double(), nb.offset.double())


@dataclass
class MeshClips:
    """Named clips of one mesh, in order: ``MeshClips({"walk": seq_a, "jump": seq_b})`` (or
    a list of (name, sequence) pairs).

    Every clip's :attr:`MeshSequence.mesh` is the same canonical mesh (same vertices,
    faces, UVs, texture and normalization); each clip has its own frames, fps and loop.
    """

    clips: dict[str, MeshSequence]
    """Clip name → its frames, in the order the files list them (the first is the default)."""

    def __post_init__(self) -> None:
        if isinstance(self.clips, Mapping):
            items = list(self.clips.items())
        else:
            items = list(self.clips)
        if not items:
            raise ExportError("a set of clips needs at least one clip")
        check_clip_names([name for name, _ in items])
        first = items[0][1]
        for name, seq in items:
            if not isinstance(seq, MeshSequence):
                raise ExportError(f"clip {name!r} must be a MeshSequence, got {type(seq).__name__}")
            if not same_mesh(seq.mesh, first.mesh):
                raise ExportError(
                    f"clip {name!r} has another mesh than clip {items[0][0]!r}: clips of one "
                    "character share one canonical mesh"
                )
        self.clips = dict(items)

    @classmethod
    def of(cls, animation: MeshSequence | MeshClips, name: str = DEFAULT_CLIP) -> MeshClips:
        """``animation`` itself if it is a :class:`MeshClips`, else a set of that one clip."""
        if isinstance(animation, MeshClips):
            return animation
        if not isinstance(animation, MeshSequence):
            raise ExportError(
                f"expected a MeshSequence or MeshClips, got {type(animation).__name__}"
            )
        return cls({name: animation})

    @property
    def names(self) -> list[str]:
        return list(self.clips)

    @property
    def first(self) -> MeshSequence:
        """The first clip (its mesh, offset and canonical positions are every clip's)."""
        return next(iter(self.clips.values()))

    @property
    def mesh(self):
        return self.first.mesh

    @property
    def single(self) -> bool:
        """One clip: writers then use today's single-animation names and layout."""
        return len(self.clips) == 1

    @property
    def num_frames(self) -> int:
        """Frames of all clips together."""
        return sum(s.num_frames for s in self.clips.values())

    def starts(self) -> dict[str, int]:
        """Clip name → the index of its first frame among all clips' frames, in order."""
        out, start = {}, 0
        for name, seq in self.clips.items():
            out[name] = start
            start += seq.num_frames
        return out

    def key_frames(self) -> dict[str, np.ndarray]:
        """Clip name → (K,) index, among all clips' frames, of the frame shown at each of its
        keyframes (:meth:`MeshSequence.key_frame`: a loop's last key is its frame 0 again)."""
        return {
            name: start + np.arange(self[name].num_keys) % self[name].num_frames
            for name, start in self.starts().items()
        }

    def items(self):
        return self.clips.items()

    def __iter__(self) -> Iterator[str]:
        return iter(self.clips)

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, name: str) -> MeshSequence:
        try:
            return self.clips[name]
        except KeyError:
            raise ExportError(f"no clip {name!r}; the clips are {', '.join(self.clips)}") from None


def unique_clip_names(clips: list[tuple[str, MeshSequence]]) -> list[tuple[str, MeshSequence]]:
    """Clips read from a file with names made valid and distinct: characters other than
    letters, digits and ``_`` become ``_``, a leading digit or a reserved name gets
    ``clip_`` before it, and a repeat (ignoring case) gets ``_2``, ``_3`` …"""
    out, seen = [], set()
    for name, seq in clips:
        base = re.sub(r"[^A-Za-z0-9_]", "_", str(name)) or DEFAULT_CLIP
        if base[0].isdigit() or base.lower() in RESERVED_CLIP_NAMES:
            base = f"clip_{base}"
        new, n = base, 1
        while new.lower() in seen:
            n += 1
            new = f"{base}_{n}"
        seen.add(new.lower())
        out.append((new, seq))
    return out
