"""OBJ sequences: a folder of ``frame_0000.obj …`` sharing one ``.mtl`` and one texture.

Every frame lists the same vertices in the same order (``v x y z``, with ``r g b`` after
them when the mesh has vertex colors), the same face-varying texture coordinates
(``vt``, v up as in OBJ) and the same faces (``f v/vt`` or ``f v/vt/vn`` with per-vertex
normals): a tool that imports frame files one by one gets consistent topology. The first
line of each file records the frame rate (``# textmesh4d frame 3/64 fps=24``).

OBJ has no rest pose: reading a sequence takes frame 0 as the canonical mesh.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from textmesh4d.errors import ExportError
from textmesh4d.export.sequence import MeshSequence, texture_from_png, texture_to_png
from textmesh4d.fileio import atomic_dir
from textmesh4d.geometry.mesh import Mesh

MATERIAL_FILE = "material.mtl"
TEXTURE_FILE = "texture.png"
_MATERIAL = "material"
_FPS = re.compile(rb"fps=([0-9.eE+-]+)")


def frame_name(i: int, length: int) -> str:
    """``frame_0007.obj``: zero-padded to four digits (more for 10 000 frames or more)."""
    return f"frame_{i:0{max(4, len(str(length - 1)))}d}.obj"


def _rows(fmt: str, array: np.ndarray, chunk: int = 16384) -> bytes:
    """One ``fmt`` line per row of ``array``, formatted a chunk of rows per C-level pass
    (chunks bound the Python numbers alive at once)."""
    parts = []
    for start in range(0, len(array), chunk):
        block = array[start : start + chunk]
        parts.append(((fmt * len(block)) % tuple(block.ravel().tolist())).encode("ascii"))
    return b"".join(parts)


def write_obj_sequence(sequence: MeshSequence, folder: str | Path, *, force: bool = False) -> Path:
    """Write ``sequence`` as an OBJ-sequence folder (built aside, then moved into place).

    Raises OutputExistsError when ``folder`` exists and not ``force``.
    """
    folder = Path(folder)
    mesh, length = sequence.mesh, sequence.num_frames
    faces = mesh.faces.detach().cpu().numpy().astype(np.int64) + 1
    offset = sequence.offset()
    colors = (
        None
        if mesh.vertex_colors is None
        else mesh.vertex_colors.detach().cpu().double().clamp(0, 1).numpy()
    )
    has_normals = sequence.normals is not None

    # The blocks shared by every frame are formatted once.
    corners, texcoords = [faces], b""
    if mesh.has_uvs:
        corners.append(mesh.uv_faces.detach().cpu().numpy().astype(np.int64) + 1)
        texcoords = _rows("vt %.9g %.9g\n", mesh.uvs.detach().cpu().double().numpy())
    if has_normals:
        corners.append(faces)  # per-vertex normals: vn index = v index
    corner_fmt = {
        (False, False): "%d",
        (True, False): "%d/%d",
        (False, True): "%d//%d",
        (True, True): "%d/%d/%d",
    }[(mesh.has_uvs, has_normals)]
    face_block = _rows(f"f {corner_fmt} {corner_fmt} {corner_fmt}\n", np.stack(corners, -1))
    header = f"mtllib {MATERIAL_FILE}\n".encode()
    vertex_fmt = "v %.9g %.9g %.9g %.6g %.6g %.6g\n" if colors is not None else "v %.9g %.9g %.9g\n"

    with atomic_dir(folder, force) as tmp:
        for i in tqdm(
            range(length), desc="OBJ frames", unit="frame", leave=False, disable=length < 16
        ):
            positions = sequence.frame_positions(i) + offset
            if colors is not None:
                positions = np.concatenate([positions, colors], 1)
            parts = [f"# textmesh4d frame {i}/{length} fps={sequence.fps!r}\n".encode(), header]
            parts += [_rows(vertex_fmt, positions), texcoords]
            if has_normals:
                parts.append(_rows("vn %.7g %.7g %.7g\n", sequence.frame_normals(i)))
            parts += [f"usemtl {_MATERIAL}\ns off\n".encode(), face_block]
            (tmp / frame_name(i, length)).write_bytes(b"".join(parts))
        mtl = [f"newmtl {_MATERIAL}", "Ka 0 0 0", "Ks 0 0 0", "d 1", "illum 1"]
        if mesh.texture is not None:
            (tmp / TEXTURE_FILE).write_bytes(texture_to_png(mesh.texture))
            mtl += ["Kd 1 1 1", f"map_Kd {TEXTURE_FILE}"]
        else:
            mtl.append("Kd 0.8 0.8 0.8")
        (tmp / MATERIAL_FILE).write_text("\n".join(mtl) + "\n", encoding="utf-8")
    return folder


# ----------------------------------------------------------------------------- reading


@dataclass
class _ObjFrame:
    """What one OBJ file holds (indices 0-based; faces fanned into triangles)."""

    vertices: np.ndarray
    """(V,3) float64 positions."""
    colors: np.ndarray | None
    """(V,3) float64 vertex colors, or None."""
    texcoords: np.ndarray | None
    """(T,2) float64 ``vt`` values, or None."""
    normals: np.ndarray | None
    """(N,3) float64 ``vn`` values, or None."""
    face_lines: bytes
    """The raw ``f`` lines, to compare topology between frames cheaply."""
    mtllib: str | None
    """The material library named by ``mtllib``."""
    fps: float | None
    """The frame rate recorded in a textmesh4d header line."""


def _floats(lines: list[bytes], path: Path, what: str) -> np.ndarray | None:
    if not lines:
        return None
    try:
        values = np.array(b" ".join(lines).split(), dtype=np.float64)
    except ValueError:
        raise ExportError(f"{path}: malformed {what} line") from None
    width = len(lines[0].split())
    if values.size != width * len(lines):
        raise ExportError(f"{path}: {what} lines have different numbers of values")
    return values.reshape(len(lines), width)


def _read_frame(path: Path) -> _ObjFrame:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ExportError(f"{path}: cannot read ({exc.strerror})") from None
    lines = data.replace(b"\r\n", b"\n").split(b"\n")
    v = _floats([ln[2:] for ln in lines if ln.startswith(b"v ")], path, "v")
    vt = _floats([b" ".join(ln.split()[1:3]) for ln in lines if ln.startswith(b"vt ")], path, "vt")
    vn = _floats([ln[3:] for ln in lines if ln.startswith(b"vn ")], path, "vn")
    if v is None:
        raise ExportError(f"{path}: no vertices")
    if v.shape[1] not in (3, 4, 6):
        raise ExportError(f"{path}: v lines need 3 values (6 with colors), got {v.shape[1]}")
    colors = v[:, 3:] if v.shape[1] == 6 else None
    mtllib = next(
        (ln[7:].strip().decode("utf-8", "replace") for ln in lines if ln.startswith(b"mtllib ")),
        None,
    )
    fps = next((float(m.group(1)) for ln in lines[:2] if (m := _FPS.search(ln))), None)
    face_lines = b"\n".join(ln.strip() for ln in lines if ln.startswith(b"f "))
    return _ObjFrame(v[:, :3], colors, vt, vn, face_lines, mtllib, fps)


def _parse_faces(face_lines: bytes, counts: tuple[int, int, int], path: Path):
    """Triangles (F,3) of vertex, vt and vn indices (vt/vn None where absent), 0-based."""
    rows = [ln.split()[1:] for ln in face_lines.split(b"\n") if ln]
    if not rows:
        raise ExportError(f"{path}: no faces")
    sizes = np.array([len(r) for r in rows])
    if sizes.min() < 3:
        raise ExportError(f"{path}: a face has fewer than 3 corners")
    tokens = [t for r in rows for t in r]
    slots = np.zeros((len(tokens), 3), np.int64)  # 0 marks an absent index
    for k, tok in enumerate(tokens):
        for j, part in enumerate(tok.split(b"/")[:3]):
            if part:
                slots[k, j] = int(part)
    for j, n in enumerate(counts):
        col = slots[:, j]
        col[col < 0] += n + 1  # negative indices count back from the end
        if ((col < 0) | (col > n)).any():
            raise ExportError(f"{path}: a face index is outside 1..{n}")
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    tri = np.array(
        [
            (s, s + k, s + k + 1)
            for s, n in zip(starts.tolist(), sizes.tolist())
            for k in range(1, n - 1)
        ]
    )
    out = []
    for j in range(3):
        col = slots[tri, j]
        present = col > 0
        if j > 0 and not present.all():
            if present.any():
                raise ExportError(
                    f"{path}: some faces have {('texture', 'normal')[j - 1]} indices and some do not"
                )
            out.append(None)
        else:
            if not present.all():
                raise ExportError(f"{path}: a face corner has no vertex index")
            out.append(col - 1)
    return out


def _find_texture(folder: Path, mtllib: str | None) -> Path | None:
    if not mtllib or not (folder / mtllib).is_file():
        return None
    for line in (folder / mtllib).read_text(encoding="utf-8", errors="replace").splitlines():
        parts = line.strip().split(maxsplit=1)
        if len(parts) == 2 and parts[0] == "map_Kd":
            name = parts[1].strip()
            for candidate in (name, name.split()[-1]):  # a plain name, or the name after options
                if (folder / candidate).is_file():
                    return folder / candidate
    return None


def _natural_key(path: Path) -> list:
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", path.name)]


def read_obj_sequence(folder: str | Path, *, fps: float | None = None) -> MeshSequence:
    """Read an OBJ-sequence folder: every ``*.obj`` in natural name order is one frame.

    Frames must agree in topology (vertex count, faces, texture coordinates); the first
    that does not gives a one-line ExportError naming it. The texture is the ``map_Kd``
    of the first frame's ``mtllib``. ``fps`` defaults to the recorded rate, else 24.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ExportError(f"{folder}: not a folder of OBJ frames")
    files = sorted(
        (p for p in folder.iterdir() if p.suffix.lower() == ".obj" and p.is_file()),
        key=_natural_key,
    )
    if not files:
        raise ExportError(f"{folder}: no .obj files")
    first = _read_frame(files[0])
    counts = (
        len(first.vertices),
        0 if first.texcoords is None else len(first.texcoords),
        0 if first.normals is None else len(first.normals),
    )
    faces, uv_faces, normal_faces = _parse_faces(first.face_lines, counts, files[0])
    # Normals are kept when they are per vertex (each corner's vn index is its v index).
    per_vertex_normals = (
        normal_faces is not None and counts[2] == counts[0] and np.array_equal(normal_faces, faces)
    )
    frames = np.empty((len(files), counts[0], 3), np.float32)
    normals = np.empty_like(frames) if per_vertex_normals else None
    for i, path in enumerate(
        tqdm(files, desc="OBJ frames", unit="frame", leave=False, disable=len(files) < 16)
    ):
        frame = first if i == 0 else _read_frame(path)
        if len(frame.vertices) != counts[0]:
            raise ExportError(
                f"{path.name}: {len(frame.vertices)} vertices where {files[0].name} has {counts[0]} (frames must share topology)"
            )
        if i and frame.face_lines != first.face_lines:
            other = _parse_faces(frame.face_lines, counts, path)
            same = all(
                (a is None and b is None)
                or (a is not None and b is not None and np.array_equal(a, b))
                for a, b in zip(other, (faces, uv_faces, normal_faces))
            )
            if not same:
                raise ExportError(
                    f"{path.name}: faces differ from {files[0].name} (frames must share topology)"
                )
        frames[i] = frame.vertices
        if normals is not None:
            if frame.normals is None or len(frame.normals) != counts[0]:
                raise ExportError(f"{path.name}: normals differ from {files[0].name}")
            n = frame.normals
            normals[i] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)

    texture_file = _find_texture(folder, first.mtllib)
    texture = (
        texture_from_png(texture_file.read_bytes(), str(texture_file)) if texture_file else None
    )
    uvs = None
    if uv_faces is not None:
        uvs = torch.from_numpy(first.texcoords.astype(np.float32))
        uv_faces = torch.from_numpy(uv_faces)
    colors = None if first.colors is None else torch.from_numpy(first.colors.astype(np.float32))
    mesh = Mesh(
        torch.from_numpy(frames[0].copy()), torch.from_numpy(faces), uvs, uv_faces, texture, colors
    )
    mesh.report.source = str(folder)
    rate = fps if fps is not None else (first.fps or 24.0)
    return MeshSequence(
        mesh, torch.from_numpy(frames), rate, None if normals is None else torch.from_numpy(normals)
    )
