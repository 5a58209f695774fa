"""Animated glTF 2.0 binary (.glb): one mesh, one morph target per frame, a weights animation.

Layout of the files written here (glTF 2.0 specification, "Binary glTF" and "Morph Targets"):

- one node (translation = the normalization offset, in double precision in the JSON), one
  mesh with one triangle primitive;
- the base attributes are the canonical mesh: ``POSITION`` (with accessor min/max),
  ``TEXCOORD_0`` (v flipped: glTF puts (0,0) at the top-left of the image), ``COLOR_0``
  and ``NORMAL`` when the sequence has them, and ``_CANONICAL_INDEX`` (FLOAT): the
  welded vertex each glTF vertex copies — UV seams split vertices in glTF, and this is
  how :func:`read_glb` gives back the welded mesh exactly;
- frame i is morph target i (``POSITION`` deltas, ``NORMAL`` deltas when normals are
  given), named ``frame_0000`` … in ``mesh.extras.targetNames`` (Blender's shape-key names);
- one animation with a LINEAR ``weights`` channel: keyframe i at time i / fps has weight 1
  on target i and 0 elsewhere, so playback passes exactly through every frame;
- the texture as the PBR base color (PNG embedded in the binary chunk).

A looping sequence (``MeshSequence.loop``) has one more keyframe, at time L / fps, with
frame 0's weights, and ``mesh.extras.textmesh4d.loop = true``. Several clips
(:class:`~textmesh4d.export.clips.MeshClips`) share the mesh: the targets are every clip's
frames in order (named ``<clip>_0000`` …), and each clip is one animation named after it
whose weights drive its own targets (the others stay 0), with its fps and loop in its
``extras.textmesh4d``; ``mesh.extras.textmesh4d.clips`` lists the names.

The binary chunk is streamed frame by frame: a writer holds one frame of deltas at a time.
"""

from __future__ import annotations

import functools
import warnings
from pathlib import Path

import numpy as np
import torch

from textmesh4d.errors import ExportError
from textmesh4d.export.clips import DEFAULT_CLIP, MeshClips, unique_clip_names
from textmesh4d.export.gltf_core import (  # noqa: F401  (CANONICAL_INDEX, split_seams: public here too)
    _ARRAY_BUFFER,
    CANONICAL_INDEX,
    _apply,
    _Builder,
    _Glb,
    _min_max,
    add_material,
    add_surface,
    clip_extras,
    clip_meta,
    split_seams,
    vertex_normals,
    write_document,
)
from textmesh4d.export.gltf_skin import skinned_clips
from textmesh4d.export.sequence import MeshSequence
from textmesh4d.fileio import check_writable
from textmesh4d.geometry.mesh import Mesh


def write_glb(
    animation: MeshSequence | MeshClips, path: str | Path, *, force: bool = False
) -> Path:
    """Write a sequence, or a set of clips, as an animated GLB at ``path`` (atomic).

    One sequence (or a set of one clip) gives the layout of the module docstring. Several
    clips share the mesh and its morph targets: clip c's frames are targets
    ``<c>_0000`` …, and glTF animation ``c`` drives them alone (the weights of the other
    clips' targets stay 0). A looping clip ends with frame 0 again at time L / fps.
    Raises OutputExistsError when ``path`` exists and not ``force``.
    """
    path = check_writable(path, force)
    clips = MeshClips.of(animation)
    first, mesh = clips.first, clips.mesh
    split = split_seams(mesh)
    canon = split.canonical
    count = len(canon)
    base = first.canonical_positions()[canon].astype(np.float32)
    base_exact = base.astype(np.float64)  # deltas against the stored base: one rounding only
    # target t shows frame i of one clip
    refs = [(seq, i) for seq in clips.clips.values() for i in range(seq.num_frames)]
    total = len(refs)

    def position_delta(t: int) -> np.ndarray:
        seq, i = refs[t]
        return (seq.frame_positions(i)[canon] - base_exact).astype(np.float32)

    def position_bytes(t: int) -> bytes:
        return position_delta(t).tobytes()

    def normal_bytes(t: int) -> bytes:
        seq, i = refs[t]
        return (seq.frame_normals(i)[canon] - base_normals).astype(np.float32).tobytes()

    b = _Builder()
    attributes = {"POSITION": b.array(base, "VEC3", bounds=True)}
    base_normals = None
    if all(seq.normals is not None for seq in clips.clips.values()):
        faces_np = mesh.faces.detach().cpu().numpy()
        base_normals = vertex_normals(first.canonical_positions(), faces_np)[canon].astype(
            np.float32
        )
        attributes["NORMAL"] = b.array(base_normals, "VEC3")
    indices = add_surface(b, attributes, mesh, split)

    # Morph targets: min/max must precede the binary chunk, so a first pass measures them.
    bounds = [_min_max(position_delta(t)) for t in range(total)]
    frame_bytes = count * 12

    # One buffer view per target: the validator wants byteStride on shared vertex views.
    targets = []
    for t in range(total):
        view = b.view(frame_bytes, functools.partial(position_bytes, t), _ARRAY_BUFFER)
        targets.append({"POSITION": b.accessor(view, count, "VEC3", **bounds[t])})
    if base_normals is not None:
        for t, target in enumerate(targets):
            view = b.view(frame_bytes, functools.partial(normal_bytes, t), _ARRAY_BUFFER)
            target["NORMAL"] = b.accessor(view, count, "VEC3")

    animations, names = [], []
    for name, frames in clips.key_frames().items():
        seq = clips[name]
        weights = np.zeros((seq.num_keys, total), np.float32)
        weights[np.arange(seq.num_keys), frames] = 1.0  # a loop's last key: frame 0
        time_acc = b.array(seq.key_times().astype(np.float32), "SCALAR", target=None, bounds=True)
        weights_acc = b.array(weights.reshape(-1), "SCALAR", target=None)
        entry = {
            "name": name,
            "samplers": [{"input": time_acc, "output": weights_acc, "interpolation": "LINEAR"}],
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
        }
        if not clips.single:
            entry["extras"] = {"textmesh4d": clip_extras(seq)}
        animations.append(entry)
        prefix = "frame" if clips.single else name
        names += [f"{prefix}_{i:04d}" for i in range(seq.num_frames)]

    primitive = {
        "attributes": attributes,
        "indices": indices,
        "mode": 4,
        "targets": targets,
        "material": 0,
    }
    ours = clip_extras(first) if clips.single else {"fps": first.fps, "clips": clips.names}
    doc: dict = {
        "asset": {"version": "2.0", "generator": "textmesh4d"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "mesh", "mesh": 0}],
        "meshes": [
            {
                "name": "mesh",
                "primitives": [primitive],
                "weights": [1.0] + [0.0] * (total - 1),
                "extras": {"targetNames": names, "textmesh4d": ours},
            }
        ],
        "animations": animations,
    }
    offset = first.offset()
    if np.any(offset != 0):
        doc["nodes"][0]["translation"] = [float(x) for x in offset]
    add_material(doc, b, mesh)
    return write_document(path, doc, b)


def read_glb(path: str | Path) -> MeshSequence:
    """Read a GLB into a :class:`MeshSequence` in world units (no normalization).

    Frames are the keyframes of the first animation's ``weights`` channel on the mesh's
    node (any weights, not only one-hot), else one frame per morph target, else the base
    mesh alone; a loop's repeated last key is dropped (``loop`` is set again). Vertices
    split at UV seams are welded back through ``_CANONICAL_INDEX`` when the file has it
    (files from :func:`write_glb` do). A skinned mesh without morph targets (``textmesh4d
    rig``'s GLBs) is skinned at each keyframe of its animation
    (:func:`~textmesh4d.export.gltf_skin.skinned_clips`). :func:`read_glb_clips` reads
    every animation.
    """
    return _read(Path(path), every=False)[0][1]


def read_glb_clips(path: str | Path) -> MeshClips:
    """Every animation of a GLB as a :class:`MeshClips`, named after the animations.

    Morph-target animations (:func:`write_glb`'s) and skinned ones (``textmesh4d rig``'s)
    are read as :func:`read_glb` reads the first. Names that are not valid clip names
    (:data:`~textmesh4d.export.clips.CLIP_NAME`) are made so (``Take 001`` → ``Take_001``;
    a repeat gets ``_2``); a file with no animation is one clip, ``animation``.
    """
    return MeshClips(dict(_read(Path(path), every=True)))


def _read(path: Path, every: bool) -> list[tuple[str, MeshSequence]]:
    try:
        clips = _read_glb(path, every)
        if clips[0][1].num_frames == 1 and len(clips) == 1:
            clips = skinned_clips(path, clips[0][1], every) or clips
        return clips
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        # a JSON that names missing entries, or data shorter than its accessors
        raise ExportError(f"{path}: malformed glTF ({type(exc).__name__}: {exc})") from None


def _read_glb(path: Path, every: bool) -> list[tuple[str, MeshSequence]]:
    glb = _Glb(path)
    doc = glb.doc
    node_index = next((i for i, n in enumerate(doc.get("nodes", [])) if "mesh" in n), None)
    if node_index is None:
        raise ExportError(f"{path}: the file has no mesh")
    gl_mesh = doc["meshes"][doc["nodes"][node_index]["mesh"]]
    if len(gl_mesh["primitives"]) > 1:
        warnings.warn(
            f"{path}: only the first of {len(gl_mesh['primitives'])} primitives is read",
            stacklevel=2,
        )
    prim = gl_mesh["primitives"][0]
    if prim.get("mode", 4) != 4:
        raise ExportError(
            f"{path}: primitive mode {prim['mode']} is not supported (triangles, 4, are)"
        )
    attrs = prim["attributes"]
    if "POSITION" not in attrs:
        raise ExportError(f"{path}: the mesh has no POSITION attribute")
    base = glb.accessor(attrs["POSITION"]).astype(np.float64)
    count = len(base)
    indices = (
        glb.accessor(prim["indices"]).reshape(-1) if "indices" in prim else np.arange(count)
    ).astype(np.int64)
    if len(indices) % 3 or (len(indices) and indices.max() >= count):
        raise ExportError(f"{path}: triangle indices do not fit {count} vertices")
    if CANONICAL_INDEX in attrs:
        canon = np.rint(glb.accessor(attrs[CANONICAL_INDEX]).reshape(-1)).astype(np.int64)
    else:
        canon = np.arange(count)
    num_welded = int(canon.max()) + 1
    first = np.full(num_welded, -1, np.int64)
    first[canon[::-1]] = np.arange(count)[::-1]  # one glTF vertex standing for each welded one
    if (first < 0).any():
        raise ExportError(f"{path}: {CANONICAL_INDEX} skips welded vertices")

    matrix = glb.world_matrix(node_index)
    linear, shift = matrix[:3, :3], matrix[:3, 3]
    normal_matrix = np.linalg.inv(linear).T

    def to_world(p: np.ndarray) -> np.ndarray:
        return _apply(linear, p[first]) + shift

    faces = canon[indices].reshape(-1, 3)
    uvs = uv_faces = None
    if "TEXCOORD_0" in attrs:
        tc = glb.accessor(attrs["TEXCOORD_0"]).astype(np.float64)
        flipped = np.stack([tc[:, 0], 1.0 - tc[:, 1]], 1).astype(np.float32)
        unique, inverse = np.unique(flipped, axis=0, return_inverse=True)
        uvs = torch.from_numpy(unique)
        uv_faces = torch.from_numpy(inverse.reshape(-1)[indices].reshape(-1, 3).astype(np.int64))
    colors = None
    if "COLOR_0" in attrs:
        colors = torch.from_numpy(glb.accessor(attrs["COLOR_0"])[first, :3].astype(np.float32))
    texture = None
    material = doc.get("materials", [{}])[prim["material"]] if "material" in prim else {}
    tex_ref = material.get("pbrMetallicRoughness", {}).get("baseColorTexture")
    if tex_ref is not None:
        texture = glb.image(tex_ref["index"])

    canonical = torch.from_numpy(to_world(base).astype(np.float32))
    mesh = Mesh(canonical, torch.from_numpy(faces), uvs, uv_faces, texture, colors)
    mesh.report.source = str(path)

    targets = prim.get("targets", [])
    has_normals = "NORMAL" in attrs and targets and all("NORMAL" in t for t in targets)
    base_n = glb.accessor(attrs["NORMAL"]).astype(np.float64) if has_normals else None
    extras = gl_mesh.get("extras", {}).get("textmesh4d", {})
    out = []
    for name, weights, fps, loop in _animations(glb, node_index, len(targets), extras, every):
        frames = np.empty((len(weights), num_welded, 3), np.float32)
        normals = np.empty_like(frames) if has_normals else None
        for k, w in enumerate(weights):
            pos = base.copy()
            nrm = base_n.copy() if has_normals else None
            for j in np.flatnonzero(w):
                if "POSITION" in targets[j]:
                    pos += w[j] * glb.accessor(targets[j]["POSITION"])
                if has_normals:
                    nrm += w[j] * glb.accessor(targets[j]["NORMAL"])
            frames[k] = to_world(pos)
            if has_normals:
                n = _apply(normal_matrix, nrm[first])
                normals[k] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        normals_t = None if normals is None else torch.from_numpy(normals)
        sequence = MeshSequence(mesh, torch.from_numpy(frames), fps, normals_t, loop=loop)
        out.append((name, sequence))
    return unique_clip_names(out)


def _animations(
    glb: _Glb, node_index: int, num_targets: int, extras: dict, every: bool
) -> list[tuple[str, np.ndarray, float, bool]]:
    """(name, (K, num_targets) weights of each frame to read, fps, loop) per animation with a
    ``weights`` channel on the node (the first only unless ``every``); a loop's repeated
    last key is dropped. With no such animation: one per target, or the base alone."""
    found = []
    for index, anim in enumerate(glb.doc.get("animations", [])):
        for ch in anim.get("channels", []):
            if ch["target"].get("node") == node_index and ch["target"]["path"] == "weights":
                found.append((index, anim, anim["samplers"][ch["sampler"]]))
                break
        if found and not every:
            break
    if num_targets == 0 or not found:
        weights = np.zeros((1, 0)) if num_targets == 0 else np.eye(num_targets)
        return [(DEFAULT_CLIP, weights, float(extras.get("fps") or 24.0), False)]
    out = []
    for index, anim, sampler in found:
        times = glb.accessor(sampler["input"]).reshape(-1).astype(np.float64)
        w = glb.accessor(sampler["output"]).astype(np.float64).reshape(-1, num_targets)
        if sampler.get("interpolation") == "CUBICSPLINE":
            w = w.reshape(len(times), 3, num_targets)[:, 1]  # (in-tangent, value, out-tangent)
        w = w[: len(times)]
        fps, loop = clip_meta(glb.doc, index, times)
        if loop and len(w) > 1:
            w = w[:-1]
        out.append((anim.get("name") or DEFAULT_CLIP, w, fps, loop))
    return out
