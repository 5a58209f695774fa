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

The binary chunk is streamed frame by frame: a writer holds one frame of deltas at a time.
"""

from __future__ import annotations

import functools
import warnings
from pathlib import Path

import numpy as np
import torch

from textmesh4d.errors import ExportError
from textmesh4d.export.gltf_core import (  # noqa: F401  (CANONICAL_INDEX, split_seams: public here too)
    _ARRAY_BUFFER,
    CANONICAL_INDEX,
    _apply,
    _Builder,
    _Glb,
    _min_max,
    add_material,
    add_surface,
    split_seams,
    vertex_normals,
    write_document,
)
from textmesh4d.export.gltf_skin import skinned_sequence
from textmesh4d.export.sequence import MeshSequence
from textmesh4d.fileio import check_writable
from textmesh4d.geometry.mesh import Mesh


def write_glb(sequence: MeshSequence, path: str | Path, *, force: bool = False) -> Path:
    """Write ``sequence`` as an animated GLB at ``path`` (atomic; see the module docstring).

    Raises OutputExistsError when ``path`` exists and not ``force``.
    """
    path = check_writable(path, force)
    mesh, length = sequence.mesh, sequence.num_frames
    split = split_seams(mesh)
    canon = split.canonical
    count = len(canon)
    base = sequence.canonical_positions()[canon].astype(np.float32)
    base_exact = base.astype(np.float64)  # deltas against the stored base: one rounding only

    def position_delta(i: int) -> np.ndarray:
        return (sequence.frame_positions(i)[canon] - base_exact).astype(np.float32)

    def position_bytes(i: int) -> bytes:
        return position_delta(i).tobytes()

    def normal_bytes(i: int) -> bytes:
        return (sequence.frame_normals(i)[canon] - base_normals).astype(np.float32).tobytes()

    b = _Builder()
    attributes = {"POSITION": b.array(base, "VEC3", bounds=True)}
    base_normals = None
    if sequence.normals is not None:
        faces_np = mesh.faces.detach().cpu().numpy()
        base_normals = vertex_normals(sequence.canonical_positions(), faces_np)[canon].astype(
            np.float32
        )
        attributes["NORMAL"] = b.array(base_normals, "VEC3")
    indices = add_surface(b, attributes, mesh, split)

    # Morph targets: min/max must precede the binary chunk, so a first pass measures them.
    bounds = [_min_max(position_delta(i)) for i in range(length)]
    frame_bytes = count * 12

    # One buffer view per target: the validator wants byteStride on shared vertex views.
    targets = []
    for i in range(length):
        view = b.view(frame_bytes, functools.partial(position_bytes, i), _ARRAY_BUFFER)
        targets.append({"POSITION": b.accessor(view, count, "VEC3", **bounds[i])})
    if base_normals is not None:
        for i, target in enumerate(targets):
            view = b.view(frame_bytes, functools.partial(normal_bytes, i), _ARRAY_BUFFER)
            target["NORMAL"] = b.accessor(view, count, "VEC3")

    times = (np.arange(length, dtype=np.float64) / sequence.fps).astype(np.float32)
    time_acc = b.array(times, "SCALAR", target=None, bounds=True)
    weights_acc = b.array(np.eye(length, dtype=np.float32).reshape(-1), "SCALAR", target=None)

    primitive = {
        "attributes": attributes,
        "indices": indices,
        "mode": 4,
        "targets": targets,
        "material": 0,
    }
    doc: dict = {
        "asset": {"version": "2.0", "generator": "textmesh4d"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "mesh", "mesh": 0}],
        "meshes": [
            {
                "name": "mesh",
                "primitives": [primitive],
                "weights": [1.0] + [0.0] * (length - 1),
                "extras": {
                    "targetNames": [f"frame_{i:04d}" for i in range(length)],
                    "textmesh4d": {"fps": sequence.fps},
                },
            }
        ],
        "animations": [
            {
                "name": "animation",
                "samplers": [{"input": time_acc, "output": weights_acc, "interpolation": "LINEAR"}],
                "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
            }
        ],
    }
    offset = sequence.offset()
    if np.any(offset != 0):
        doc["nodes"][0]["translation"] = [float(x) for x in offset]
    add_material(doc, b, mesh)
    return write_document(path, doc, b)


def read_glb(path: str | Path) -> MeshSequence:
    """Read a GLB into a :class:`MeshSequence` in world units (no normalization).

    Frames are the keyframes of the first animation's ``weights`` channel on the mesh's
    node (any weights, not only one-hot), else one frame per morph target, else the base
    mesh alone. Vertices split at UV seams are welded back through ``_CANONICAL_INDEX``
    when the file has it (files from :func:`write_glb` do). A skinned mesh without morph
    targets (``textmesh4d rig``'s GLBs) is skinned at each keyframe of its animation
    (:func:`~textmesh4d.export.gltf_skin.skinned_sequence`).
    """
    path = Path(path)
    try:
        sequence = _read_glb(path)
        if sequence.num_frames == 1:
            sequence = skinned_sequence(path, sequence)
        return sequence
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        # a JSON that names missing entries, or data shorter than its accessors
        raise ExportError(f"{path}: malformed glTF ({type(exc).__name__}: {exc})") from None


def _read_glb(path: Path) -> MeshSequence:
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

    targets = prim.get("targets", [])
    weights = _keyframe_weights(glb, node_index, len(targets))
    frames = np.empty((len(weights), num_welded, 3), np.float32)
    has_normals = "NORMAL" in attrs and targets and all("NORMAL" in t for t in targets)
    normals = np.empty_like(frames) if has_normals else None
    base_n = glb.accessor(attrs["NORMAL"]).astype(np.float64) if has_normals else None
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

    fps = gl_mesh.get("extras", {}).get("textmesh4d", {}).get("fps") or _fps_from_times(
        glb, node_index
    )
    canonical = torch.from_numpy(to_world(base).astype(np.float32))
    mesh = Mesh(canonical, torch.from_numpy(faces), uvs, uv_faces, texture, colors)
    mesh.report.source = str(path)
    return MeshSequence(
        mesh,
        torch.from_numpy(frames),
        float(fps),
        None if normals is None else torch.from_numpy(normals),
    )


def _weights_channel(glb: _Glb, node_index: int) -> dict | None:
    for anim in glb.doc.get("animations", []):
        for ch in anim.get("channels", []):
            if ch["target"].get("node") == node_index and ch["target"]["path"] == "weights":
                return anim["samplers"][ch["sampler"]]
    return None


def _keyframe_weights(glb: _Glb, node_index: int, num_targets: int) -> np.ndarray:
    """(K, num_targets) morph weights of each frame to read."""
    if num_targets == 0:
        return np.zeros((1, 0))
    sampler = _weights_channel(glb, node_index)
    if sampler is None:
        return np.eye(num_targets)
    times = glb.accessor(sampler["input"]).reshape(-1)
    out = glb.accessor(sampler["output"]).astype(np.float64).reshape(-1, num_targets)
    if sampler.get("interpolation") == "CUBICSPLINE":
        out = out.reshape(len(times), 3, num_targets)[:, 1]  # (in-tangent, value, out-tangent)
    return out[: len(times)]


def _fps_from_times(glb: _Glb, node_index: int) -> float:
    sampler = _weights_channel(glb, node_index)
    if sampler is None:
        return 24.0
    times = glb.accessor(sampler["input"]).reshape(-1).astype(np.float64)
    steps = np.diff(times)
    return float(1.0 / np.median(steps)) if len(steps) and np.median(steps) > 0 else 24.0
