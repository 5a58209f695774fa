"""The glTF 2.0 binary (.glb) builder and reader both glTF exporters share.

:class:`_Builder` collects accessors and buffer views (their bytes, or functions that make
them when the file is written), :func:`write_document` streams a GLB from it,
:func:`split_seams` / :func:`add_surface` / :func:`add_material` lay out the mesh and its
material, and :class:`_Glb` parses a GLB back. The morph-target exporter
(:mod:`~textmesh4d.export.gltf`) and the skinned one (:mod:`~textmesh4d.export.gltf_skin`)
import from here; this module imports neither.
"""

from __future__ import annotations

import base64
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from textmesh4d.errors import ExportError
from textmesh4d.export.sequence import MeshSequence, texture_from_png, texture_to_png
from textmesh4d.fileio import atomic_path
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


def clip_extras(sequence: MeshSequence) -> dict:
    """What ``extras.textmesh4d`` records of a clip: its fps, and ``loop`` when it loops."""
    out: dict = {"fps": sequence.fps}
    if sequence.loop:
        out["loop"] = True
    return out


def clip_meta(doc: dict, index: int, times: np.ndarray) -> tuple[float, bool]:
    """(fps, loop) of animation ``index``: from its ``extras.textmesh4d`` (several clips),
    else for the first animation from the mesh's (one clip), else fps from the key times."""
    ours = doc["animations"][index].get("extras", {}).get("textmesh4d")
    if ours is None and index == 0:
        meshes = [m.get("extras", {}).get("textmesh4d") for m in doc.get("meshes", [])]
        ours = next((m for m in meshes if m), None)
    ours = ours or {}
    fps = ours.get("fps")
    if not fps:
        steps = np.diff(np.asarray(times, np.float64).reshape(-1))
        fps = 1.0 / np.median(steps) if len(steps) and np.median(steps) > 0 else 24.0
    return float(fps), bool(ours.get("loop", False))
