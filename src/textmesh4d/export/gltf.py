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

import base64
import functools
import json
import struct
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from textmesh4d.errors import ExportError
from textmesh4d.export.sequence import MeshSequence, texture_from_png, texture_to_png
from textmesh4d.fileio import atomic_path, check_writable
from textmesh4d.geometry.mesh import Mesh

_MAGIC = 0x46546C67  # "glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_FLOAT, _UINT = 5126, 5125
_COMPONENTS = {
    5120: np.int8,
    5121: np.uint8,
    5122: np.int16,
    5123: np.uint16,
    5125: np.uint32,
    5126: np.float32,
}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
CANONICAL_INDEX = "_CANONICAL_INDEX"
"""The custom vertex attribute (FLOAT; glTF allows no UNSIGNED_INT attributes) that maps
each glTF vertex to its welded vertex."""
_FLOAT_EXACT = 2**24  # float32 holds every integer up to here


def _pad4(n: int) -> int:
    return (n + 3) & ~3


@dataclass
class _Split:
    """glTF vertices: one per distinct (vertex, UV) corner pair of the welded mesh."""

    canonical: np.ndarray
    """(G,) int64 welded vertex of each glTF vertex."""
    indices: np.ndarray
    """(F,3) uint32 triangle corners as glTF vertex indices."""
    texcoords: np.ndarray | None
    """(G,2) float32 glTF texture coordinates (v flipped), or None."""


def split_seams(mesh: Mesh) -> _Split:
    """Split welded vertices along UV seams: a glTF vertex per distinct (vertex, uv) pair."""
    faces = mesh.faces.detach().cpu().numpy().astype(np.int64)
    if not mesh.has_uvs:
        return _Split(np.arange(mesh.num_vertices), faces.astype(np.uint32), None)
    uvs = mesh.uvs.detach().cpu().double().numpy()
    uv_faces = mesh.uv_faces.detach().cpu().numpy().astype(np.int64)
    key = faces.reshape(-1) * uvs.shape[0] + uv_faces.reshape(-1)
    unique, inverse = np.unique(key, return_inverse=True)
    uv = uvs[unique % uvs.shape[0]]
    texcoords = np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1).astype(np.float32)
    return _Split(unique // uvs.shape[0], inverse.reshape(-1, 3).astype(np.uint32), texcoords)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,3) unit area-weighted vertex normals of a triangle mesh; +Z where undefined."""
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], face_n)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 1e-30, n / np.maximum(length, 1e-30), [0.0, 0.0, 1.0])


@dataclass
class _Builder:
    """The JSON's accessors and buffer views, with the binary blocks they describe, in order."""

    accessors: list[dict] = field(default_factory=list)
    views: list[dict] = field(default_factory=list)
    blocks: list = field(default_factory=list)
    """Per buffer view: its bytes, or a function making them when the file is written."""
    length: int = 0

    def view(self, nbytes: int, data, target: int | None = None) -> int:
        entry = {"buffer": 0, "byteOffset": self.length, "byteLength": nbytes}
        if target is not None:
            entry["target"] = target
        self.views.append(entry)
        self.blocks.append(data)
        self.length += _pad4(nbytes)
        return len(self.views) - 1

    def accessor(
        self, view: int, count: int, kind: str, component: int = _FLOAT, offset: int = 0, **extra
    ) -> int:
        entry = {
            "bufferView": view,
            "componentType": component,
            "count": int(count),
            "type": kind,
            **extra,
        }
        if offset:
            entry["byteOffset"] = offset
        self.accessors.append(entry)
        return len(self.accessors) - 1

    def array(
        self,
        a: np.ndarray,
        kind: str,
        component: int = _FLOAT,
        target: int | None = _ARRAY_BUFFER,
        bounds: bool = False,
    ) -> int:
        data = np.ascontiguousarray(a).tobytes()
        extra = _min_max(a) if bounds else {}
        return self.accessor(self.view(len(data), data, target), len(a), kind, component, **extra)


def _min_max(a: np.ndarray) -> dict:
    a = a.reshape(len(a), -1)
    return {"min": [float(x) for x in a.min(0)], "max": [float(x) for x in a.max(0)]}


def add_surface(b: _Builder, attributes: dict, mesh: Mesh, split: _Split) -> int:
    """Add ``TEXCOORD_0``, ``COLOR_0`` and ``_CANONICAL_INDEX`` to ``attributes``; the index accessor."""
    canon = split.canonical
    if split.texcoords is not None:
        attributes["TEXCOORD_0"] = b.array(split.texcoords, "VEC2")
    if mesh.vertex_colors is not None:
        colors = mesh.vertex_colors.detach().cpu().float().clamp(0, 1).numpy()[canon]
        attributes["COLOR_0"] = b.array(colors, "VEC3")
    if len(canon) > _FLOAT_EXACT:
        raise ExportError(
            f"{len(canon)} glTF vertices: more than {_FLOAT_EXACT} cannot be indexed exactly"
        )
    attributes[CANONICAL_INDEX] = b.array(canon.astype(np.float32), "SCALAR")
    return b.array(split.indices.reshape(-1), "SCALAR", _UINT, _ELEMENT_ARRAY_BUFFER)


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


def add_material(doc: dict, b: _Builder, mesh: Mesh) -> None:
    """Material 0 of ``doc``: matte PBR, with ``mesh.texture`` (PNG in ``b``) as base color."""
    material: dict = {
        "name": "material",
        "doubleSided": True,
        "pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 1.0},
    }
    doc["materials"] = [material]
    if mesh.texture is not None:
        png = texture_to_png(mesh.texture)
        doc["images"] = [{"bufferView": b.view(len(png), png), "mimeType": "image/png"}]
        doc["samplers"] = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497}]
        doc["textures"] = [{"source": 0, "sampler": 0}]
        material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0}


def write_document(path: Path, doc: dict, b: _Builder) -> Path:
    """Write ``doc`` with the accessors, views and binary blocks of ``b`` as a GLB (atomic)."""
    doc["accessors"], doc["bufferViews"] = b.accessors, b.views
    doc["buffers"] = [{"byteLength": b.length}]

    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * (_pad4(len(text)) - len(text))
    total = 12 + 8 + len(text) + 8 + b.length
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(struct.pack("<III", _MAGIC, 2, total))
        fh.write(struct.pack("<II", len(text), _CHUNK_JSON) + text)
        fh.write(struct.pack("<II", b.length, _CHUNK_BIN))
        for entry, block in zip(b.views, b.blocks):
            data = block() if callable(block) else block
            fh.write(data)
            written = len(data)
            if written != entry["byteLength"]:
                raise ExportError(
                    f"{path}: buffer view of {entry['byteLength']} bytes got {written}"
                )
            fh.write(b"\0" * (_pad4(written) - written))
    return path


# ----------------------------------------------------------------------------- reading


class _Glb:
    """A parsed .glb: the JSON document and accessors read from its binary chunk."""

    def __init__(self, path: Path):
        self.path = path
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise ExportError(f"{path}: cannot read ({exc.strerror})") from None
        if len(data) < 20 or struct.unpack_from("<I", data)[0] != _MAGIC:
            raise ExportError(f"{path}: not a binary glTF file (no 'glTF' header)")
        version, total = struct.unpack_from("<II", data, 4)
        if version != 2:
            raise ExportError(f"{path}: glTF version {version} is not supported (2 is)")
        self.bin = memoryview(b"")
        pos, doc = 12, None
        while pos + 8 <= min(total, len(data)):
            size, kind = struct.unpack_from("<II", data, pos)
            chunk = memoryview(data)[pos + 8 : pos + 8 + size]
            if kind == _CHUNK_JSON:
                try:
                    doc = json.loads(bytes(chunk).decode("utf-8"))
                except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                    raise ExportError(f"{path}: malformed JSON chunk ({exc})") from None
            elif kind == _CHUNK_BIN and not len(self.bin):
                self.bin = chunk
            pos += 8 + _pad4(size)
        if doc is None:
            raise ExportError(f"{path}: no JSON chunk")
        self.doc = doc

    def buffer(self, index: int) -> memoryview:
        buf = self.doc["buffers"][index]
        uri = buf.get("uri")
        if uri is None:
            return self.bin
        return memoryview(self._uri_bytes(uri))

    def _uri_bytes(self, uri: str) -> bytes:
        if uri.startswith("data:"):
            return base64.b64decode(uri.split(",", 1)[1])
        from urllib.parse import unquote

        try:
            return (self.path.parent / unquote(uri)).read_bytes()
        except OSError as exc:
            raise ExportError(f"{self.path}: cannot read {uri} ({exc.strerror})") from None

    def view_bytes(self, index: int) -> memoryview:
        view = self.doc["bufferViews"][index]
        start = view.get("byteOffset", 0)
        data = self.buffer(view["buffer"])[start : start + view["byteLength"]]
        if len(data) != view["byteLength"]:
            raise ExportError(
                f"{self.path}: malformed glTF (buffer view {index} runs past its buffer)"
            )
        return data

    def accessor(self, index: int) -> np.ndarray:
        """(count, width) array of an accessor, as float64 for normalized integers."""
        acc = self.doc["accessors"][index]
        if "sparse" in acc:
            raise ExportError(f"{self.path}: sparse accessors are not supported")
        dtype = np.dtype(_COMPONENTS[acc["componentType"]]).newbyteorder("<")
        width, count = _WIDTH[acc["type"]], acc["count"]
        if "bufferView" not in acc:
            return np.zeros((count, width), dtype)
        view = self.doc["bufferViews"][acc["bufferView"]]
        raw = self.view_bytes(acc["bufferView"])
        stride = view.get("byteStride", 0) or dtype.itemsize * width
        start = acc.get("byteOffset", 0)
        if stride == dtype.itemsize * width:
            out = np.frombuffer(raw, dtype, count * width, start).reshape(count, width)
        else:
            rows = np.frombuffer(
                raw, np.uint8, stride * (count - 1) + dtype.itemsize * width, start
            )
            out = np.lib.stride_tricks.as_strided(
                rows, (count, dtype.itemsize * width), (stride, 1)
            ).copy()
            out = out.view(dtype).reshape(count, width)
        if acc.get("normalized") and dtype.kind in "iu":
            out = np.maximum(out.astype(np.float64) / np.iinfo(dtype).max, -1.0)
        return out

    def image(self, texture_index: int) -> torch.Tensor:
        image = self.doc["images"][self.doc["textures"][texture_index]["source"]]
        if "bufferView" in image:
            data = bytes(self.view_bytes(image["bufferView"]))
        else:
            data = self._uri_bytes(image["uri"])
        return texture_from_png(data, f"{self.path}: image")

    def world_matrix(self, node_index: int) -> np.ndarray:
        """(4,4) float64 local-to-world transform of a node (its parents included)."""
        nodes = self.doc.get("nodes", [])
        parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
        m, i = np.eye(4), node_index
        while i is not None:
            m = _local_matrix(nodes[i]) @ m
            i = parent.get(i)
        return m


def _apply(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,3) ``points @ matrix.T`` as three axpys (a 3-wide matmul is slow in BLAS)."""
    return (
        points[:, :1] * matrix[:, 0] + points[:, 1:2] * matrix[:, 1] + points[:, 2:] * matrix[:, 2]
    )


def _local_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], np.float64).reshape(4, 4).T  # column-major
    x, y, z, w = node.get("rotation", [0.0, 0.0, 0.0, 1.0])
    r = np.array(
        [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    )  # fmt: skip
    m = np.eye(4)
    m[:3, :3] = r * np.asarray(node.get("scale", [1.0, 1.0, 1.0]))
    m[:3, 3] = node.get("translation", [0.0, 0.0, 0.0])
    return m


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
            from textmesh4d.export.gltf_skin import skinned_sequence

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
