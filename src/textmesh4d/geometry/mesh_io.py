"""Reading and writing meshes: :func:`load_mesh` and :func:`save_obj`.

:func:`load_mesh` reads any file trimesh reads (OBJ, PLY, STL, OFF, GLB/glTF) into a
:class:`~textmesh4d.geometry.mesh_core.Mesh` with welded positions and face-varying UVs, so that
UV seams do not cut the surface. OBJ files are parsed here (:func:`_read_obj`: ``v``/``vt``/
``f v/vt`` are face-varying already, and trimesh's loader cannot keep them so); the other
formats store one UV per vertex and are split at seams, so their vertices are welded by
exact position while the UVs stay per corner. Validation and repairs
(:mod:`textmesh4d.geometry.mesh_repair`) then build the mesh. A missing .mtl or texture
file is a warning, not a failure. Polygons are triangulated as fans.

:func:`save_obj` writes a Wavefront OBJ atomically, with face-varying UVs, vertex colors on
the ``v`` lines and the texture as ``.mtl`` + ``.png`` beside it.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import warnings
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import torch

from textmesh4d.errors import MeshError
from textmesh4d.fileio import check_writable, write_bytes, write_text
from textmesh4d.geometry.mesh_core import Mesh, normalize_mesh
from textmesh4d.geometry.mesh_repair import _Raw, build_mesh

# An OBJ index that points before the first element (0, or too negative): fails validation.
_BAD_INDEX = -(1 << 40)


def load_mesh(path: str | os.PathLike, *, normalize: bool = False, process: bool = True) -> Mesh:
    """Read a triangle mesh file into a :class:`Mesh` (see the module docstring).

    ``normalize``: also move it into the unit box (:func:`normalize_mesh`).
    ``process``: apply the repairs (weld, drop degenerate/duplicate faces and unused
    vertices); with ``process=False`` the mesh is kept as stored (seam-split formats
    stay split) and only the fatal checks run. Raises :class:`MeshError`.
    """
    path = Path(path)
    if not path.exists():
        raise MeshError(f"{path}: no such file")
    if path.is_dir():
        raise MeshError(f"{path}: is a directory, not a mesh file")
    if not os.access(path, os.R_OK):
        raise MeshError(f"{path}: not readable (permission denied)")
    if path.stat().st_size == 0:
        raise MeshError(f"{path}: empty file")
    raw = _read_obj(path) if path.suffix.lower() == ".obj" else _read_with_trimesh(path)
    mesh = build_mesh(raw, path, process)
    for message in mesh.report.warnings:
        warnings.warn(message, stacklevel=2)
    return normalize_mesh(mesh) if normalize else mesh


def save_obj(mesh: Mesh, path: str | os.PathLike, *, force: bool = False) -> Path:
    """Write ``mesh`` as a Wavefront OBJ (atomically), with face-varying UVs.

    With a texture, ``<stem>.mtl`` and ``<stem>.png`` are written beside ``path``; vertex
    colors go on the ``v`` lines (``v x y z r g b``). Positions and UVs are written with 9
    significant digits, which round-trips float32 exactly. Existing files are only
    replaced with ``force``. Returns ``path``.
    """
    path = Path(path)
    if path.suffix.lower() != ".obj":
        raise MeshError(f"{path}: save_obj writes .obj files")
    mtl_path, png_path = path.with_suffix(".mtl"), path.with_suffix(".png")
    textured = mesh.texture is not None and mesh.has_uvs
    for p in [path, mtl_path, png_path] if textured else [path]:
        check_writable(p, force)

    v = mesh.vertices.detach().cpu().double().numpy()
    f = mesh.faces.detach().cpu().numpy() + 1
    lines = ["# textmesh4d mesh"]
    if textured:
        lines += [f"mtllib {mtl_path.name}", "usemtl material0"]
    if mesh.vertex_colors is not None:
        c = mesh.vertex_colors.detach().cpu().double().numpy()
        lines += [
            f"v {a:.9g} {b:.9g} {z:.9g} {r:.6g} {g:.6g} {bl:.6g}"
            for (a, b, z), (r, g, bl) in zip(v, c)
        ]
    else:
        lines += [f"v {a:.9g} {b:.9g} {z:.9g}" for a, b, z in v]
    if mesh.has_uvs:
        t = mesh.uvs.detach().cpu().double().numpy()
        ft = mesh.uv_faces.detach().cpu().numpy() + 1
        lines += [f"vt {a:.9g} {b:.9g}" for a, b in t]
        lines += [f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(f, ft)]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in f]

    if textured:
        from PIL import Image

        img = (mesh.texture.detach().cpu().float().clamp(0, 1) * 255).round().to(torch.uint8)
        buf = io.BytesIO()
        Image.fromarray(img.numpy(), "RGB").save(buf, format="PNG")
        write_bytes(png_path, buf.getvalue())
        write_text(mtl_path, f"newmtl material0\nKd 1 1 1\nmap_Kd {png_path.name}\n")
    write_text(path, "\n".join(lines) + "\n")
    return path


def _read_obj(path: Path) -> _Raw:
    """Parse a Wavefront OBJ: ``v`` (optionally with RGB), ``vt``, ``f``, ``mtllib``, ``usemtl``.

    The project's own parser, kept beside trimesh's loader for what that cannot do: keep
    the file's vertices welded across UV seams, with separate per-corner UV indices
    (``f v/vt``). trimesh makes one vertex per distinct (v, vt) pair, so a seam cuts the
    surface (with ``maintain_order=True`` it keeps the vertices but only one UV each); the
    Jacobian field and the Poisson solve need the one connected surface, and with
    ``process=False`` nothing would weld it again. Lines are sorted by kind in one pass;
    numbers and face corners are then converted in bulk, which keeps million-face files
    fast.
    """
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise MeshError(f"{path}: cannot read ({exc.strerror or exc})") from None
    v_lines, vt_lines, f_lines = [], [], []
    f_state = []  # per polygon: (material, vertices so far, UVs so far) for relative indices
    mtllibs: list[str] = []
    materials: dict[str, int] = {}
    current = -1
    for line in text.replace("\t", " ").splitlines():
        line = (line[: line.index("#")] if "#" in line else line).strip()
        if line.startswith("v "):
            v_lines.append(line)
        elif line.startswith("vt "):
            vt_lines.append(line)
        elif line.startswith("f "):
            f_lines.append(line)
            f_state.append((current, len(v_lines), len(vt_lines)))
        elif line.startswith("usemtl"):
            current = materials.setdefault(line[6:].strip(), len(materials))
        elif line.startswith("mtllib") and line[6:].strip():
            mtllibs.append(line[6:].strip())

    v_rows = _number_rows(v_lines, 3, path)
    raw = _Raw(positions=v_rows[:, :3], faces=np.zeros((0, 3), np.int64))
    if len(v_rows) and v_rows.shape[1] >= 6:
        c = v_rows[:, 3:6]
        raw.colors = c / 255.0 if c.max(initial=0.0) > 1.0 else c
    uv_rows = _number_rows(vt_lines, 1, path)
    if uv_rows.shape[1] == 1:  # 1D textures: v = 0
        uv_rows = np.concatenate([uv_rows, np.zeros_like(uv_rows)], axis=1)

    corner_v, corner_t, counts = _face_corners(f_lines, path)
    state = np.asarray(f_state, dtype=np.int64).reshape(-1, 3)
    per_corner = np.repeat(state, counts, axis=0)
    vi = _resolve_index(corner_v, per_corner[:, 1])
    ti = np.where(corner_t == 0, -1, _resolve_index(corner_t, per_corner[:, 2]))
    short = counts < 3
    if short.any():
        raw.warnings.append(
            f"{path.name}: ignored {int(short.sum())} faces with fewer than 3 corners"
        )
    # fan triangulation: polygon p with n corners from offset o gives (o, o+k, o+k+1), k = 1..n-2
    n_tri = np.where(short, 0, counts - 2)
    polygon = np.repeat(np.arange(len(counts)), n_tri)
    k = np.arange(int(n_tri.sum())) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
    first = (np.cumsum(counts) - counts)[polygon]
    tri = np.stack([first, first + k, first + k + 1], axis=1)
    raw.faces = vi[tri]
    raw.face_material = state[polygon, 0]
    if len(uv_rows) and len(tri):
        ft = ti[tri]
        if (ft == -1).any():
            raw.warnings.append(f"{path.name}: some faces have no texture coordinates; UVs dropped")
        else:
            raw.uvs, raw.uv_faces = uv_rows[:, :2], ft
    textures = _read_mtl_textures(path, mtllibs, raw.warnings)
    # Material index → image; identical files are read once so they share one image.
    by_file: dict[Path, np.ndarray | None] = {}
    for name in materials:
        tex = textures.get(name)
        if tex is not None and tex not in by_file:
            by_file[tex] = _read_image(tex, raw.warnings)
        raw.images.append(None if tex is None else by_file[tex])
    return raw


def _number_rows(lines: list[str], min_width: int, path: Path) -> np.ndarray:
    """(N, W) float64 from OBJ lines ``key x y ...``: W the fewest numbers on any line."""
    rows = [line.split()[1:] for line in lines]
    if not rows:
        return np.zeros((0, min_width))
    width = min(len(r) for r in rows)
    try:
        if width < min_width:
            raise ValueError
        return np.array([r[:width] for r in rows], dtype=np.float64).reshape(len(rows), width)
    except ValueError:
        bad = next(
            (ln for ln, r in zip(lines, rows) if len(r) < min_width or not all(map(_is_number, r))),
            "",
        )
        raise MeshError(f"{path}: not a valid OBJ file (malformed line: {bad[:60]!r})") from None


# One face corner: v, v/vt, v//vn or v/vt/vn (indices may be negative: relative).
_CORNER_TOKEN = r"-?\d+(?:/(?:-?\d+)?){0,2}"
_FACE_BODY = re.compile(rf"{_CORNER_TOKEN}(?: +{_CORNER_TOKEN})*")
_CORNER = re.compile(r"(-?\d+)(?:/(-?\d*))?(?:/(-?\d*))?")


def _face_corners(lines: list[str], path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw OBJ vertex and UV indices of every corner (UV 0 where a corner has none), and
    the number of corners of each ``f`` line."""
    bodies = [" ".join(line[2:].split()) for line in lines]  # single spaces: corners = spaces + 1
    joined = " ".join(bodies)
    if _FACE_BODY.fullmatch(joined) is None and joined:
        bad = next((ln for ln, b in zip(lines, bodies) if _FACE_BODY.fullmatch(b) is None), "")
        raise MeshError(f"{path}: not a valid OBJ file (malformed line: {bad[:60]!r})")
    counts = np.array([b.count(" ") + 1 for b in bodies], dtype=np.int64).reshape(-1)
    corners = _CORNER.findall(joined)
    try:
        v = np.array([c[0] for c in corners], dtype=np.int64).reshape(-1)
        t = np.array([c[1] or "0" for c in corners], dtype=np.int64).reshape(-1)
    except OverflowError:
        raise MeshError(f"{path}: face indices beyond the int64 range") from None
    return v, t, counts


def _resolve_index(raw: np.ndarray, count: np.ndarray) -> np.ndarray:
    """1-based or negative (relative to ``count`` so far) OBJ indices → 0-based.

    0 and indices before the first element become a value that fails validation.
    """
    zero_based = np.where(raw > 0, raw - 1, count + raw)
    return np.where((raw == 0) | (zero_based < 0), _BAD_INDEX, zero_based)


def _read_mtl_textures(obj_path: Path, mtllibs: list[str], messages: list[str]) -> dict[str, Path]:
    """Material name → texture file (``map_Kd``) for every material library of an OBJ.

    ``mtllibs`` holds what follows each ``mtllib``: one file name (possibly with spaces)
    or several names separated by spaces.
    """
    textures: dict[str, Path] = {}
    names: list[str] = []
    for entry in mtllibs:
        whole = (obj_path.parent / entry.replace("\\", "/")).is_file()
        names += [entry] if whole or " " not in entry else entry.split()
    for lib in dict.fromkeys(names):
        mtl = obj_path.parent / lib.replace("\\", "/")
        if not mtl.is_file():
            messages.append(
                f"{obj_path.name}: material library {lib} not found; loading without materials"
            )
            continue
        current = None
        for line in mtl.read_text(encoding="utf-8", errors="replace").splitlines():
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "newmtl":
                current = line.split(None, 1)[1].strip() if len(parts) > 1 else ""
            elif parts[0].lower() == "map_kd" and current is not None and len(parts) > 1:
                name = _map_file_name(parts[1:])
                if name:
                    textures[current] = mtl.parent / name.replace("\\", "/")
    return textures


# MTL texture-map options and how many values each takes (-o/-s/-t take one to three).
_MAP_OPTIONS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1,
                "-imfchan": 1, "-mm": 2, "-texres": 1, "-type": 1, "-o": 3, "-s": 3, "-t": 3}  # fmt: skip


def _map_file_name(tokens: list[str]) -> str:
    """The file name of a ``map_Kd`` statement: its options skipped, spaces in the name kept."""
    i = 0
    while i < len(tokens) and tokens[i].lower() in _MAP_OPTIONS:
        count = _MAP_OPTIONS[tokens[i].lower()]
        i += 1
        if count == 3:  # one to three numbers
            while count and i < len(tokens) - 1 and _is_number(tokens[i]):
                i, count = i + 1, count - 1
        else:
            i += count
    return " ".join(tokens[i:])


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _read_image(path: Path, messages: list[str]) -> np.ndarray | None:
    """(H,W,3) float32 in [0,1], row 0 at the top; None (with a warning) when unusable."""
    if not path.is_file():
        messages.append(f"texture {path.name} not found; loading without texture")
        return None
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            return _image_array(img)
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        messages.append(
            f"texture {path.name} unreadable ({type(exc).__name__}); loading without texture"
        )
        return None


def _image_array(img) -> np.ndarray:
    """A PIL image → (H,W,3) float32 RGB in [0,1]."""
    if img.mode in ("I;16", "I;16B", "I"):
        a = np.asarray(img, dtype=np.float64) / 65535.0
        return np.repeat(a[..., None], 3, axis=2).astype(np.float32)
    return np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0


def _read_with_trimesh(path: Path) -> _Raw:
    """Read a non-OBJ file with trimesh; a scene's meshes are merged with node transforms applied."""
    import trimesh

    file_type = path.suffix.lower().lstrip(".")
    if file_type not in trimesh.available_formats():
        raise MeshError(
            f"{path}: unsupported file type '{path.suffix or path.name}' (use OBJ, PLY, STL, OFF, GLB or glTF)"
        )
    try:
        scene = trimesh.load(path, file_type=file_type, force="scene", process=False)
        geometries = scene.dump(concatenate=False)
    except Exception as exc:  # trimesh raises anything from its parsers; report one line
        message = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        if isinstance(exc, (FileNotFoundError, KeyError)):  # how its resolver reports a lost file
            message = f"a file it references is missing: {message}"
        raise MeshError(f"{path}: cannot read as {file_type.upper()} ({message})") from None
    meshes = [g for g in geometries if isinstance(g, trimesh.Trimesh) and len(g.faces) > 0]
    if not meshes:
        if any(isinstance(g, trimesh.PointCloud) for g in geometries) or any(
            isinstance(g, trimesh.Trimesh) and len(g.vertices) > 0 for g in geometries
        ):
            raise MeshError(f"{path}: is a point cloud (no faces)")
        raise MeshError(
            f"{path}: no mesh found in the file (not a valid {file_type.upper()} mesh?)"
        )

    raw = _Raw(positions=np.zeros((0, 3)), faces=np.zeros((0, 3), np.int64))
    if file_type in ("gltf", "glb"):  # trimesh drops a lost texture without a word
        raw.warnings += [
            f"texture {uri} not found; loading without texture"
            for uri in _gltf_missing_images(path)
        ]
    all_uv = all(_trimesh_uv(m) is not None for m in meshes)
    if not all_uv and any(_trimesh_uv(m) is not None for m in meshes):
        raw.warnings.append(f"{path.name}: only some meshes have texture coordinates; UVs dropped")
    all_colors = all(_trimesh_colors(m) is not None for m in meshes)
    pos, faces, uvs, colors, mats = [], [], [], [], []
    image_slots: dict[bytes, int] = {}  # image content → index, so shared materials share one
    offset = 0
    for m in meshes:
        pos.append(np.asarray(m.vertices, dtype=np.float64))
        faces.append(np.asarray(m.faces, dtype=np.int64) + offset)
        if all_uv:
            uvs.append(_trimesh_uv(m))
            image = _trimesh_image(m)
            if image is None:
                mats.append(np.full(len(m.faces), -1, np.int64))
            else:
                pixels = _image_array(image)
                digest = hashlib.sha1(pixels.tobytes() + str(pixels.shape).encode()).digest()
                if digest not in image_slots:
                    image_slots[digest] = len(raw.images)
                    raw.images.append(pixels)
                mats.append(np.full(len(m.faces), image_slots[digest], np.int64))
        if all_colors:
            colors.append(_trimesh_colors(m))
        offset += len(m.vertices)
    raw.positions = np.concatenate(pos)
    raw.faces = np.concatenate(faces)
    if all_uv:
        raw.uvs = np.concatenate(uvs)
        raw.uv_faces = raw.faces.copy()  # one UV per stored vertex
        raw.face_material = np.concatenate(mats)
    if all_colors:
        raw.colors = np.concatenate(colors)
    return raw


def _gltf_missing_images(path: Path) -> list[str]:
    """The external image files (``images[].uri``) a glTF/GLB names that do not exist."""
    try:
        data = path.read_bytes()
        if data[:4] == b"glTF":  # GLB: 12-byte header, then the JSON chunk (length, type, bytes)
            data = data[20 : 20 + int.from_bytes(data[12:16], "little")]
        images = json.loads(data.decode("utf-8")).get("images", [])
    except (OSError, ValueError, AttributeError):
        return []
    uris = [im.get("uri", "") for im in images if isinstance(im, dict)]
    return [
        u
        for u in uris
        if u and not u.startswith("data:") and not (path.parent / unquote(u)).is_file()
    ]


def _trimesh_uv(m) -> np.ndarray | None:
    uv = getattr(m.visual, "uv", None) if m.visual.kind == "texture" else None
    if uv is None or len(uv) != len(m.vertices):
        return None
    return np.asarray(uv, dtype=np.float64)


def _trimesh_image(m):
    material = getattr(m.visual, "material", None)
    if material is None:
        return None
    image = getattr(material, "baseColorTexture", None)
    return image if image is not None else getattr(material, "image", None)


def _trimesh_colors(m) -> np.ndarray | None:
    if m.visual.kind != "vertex":
        return None
    c = np.asarray(m.visual.vertex_colors)
    if c.shape[0] != len(m.vertices):
        return None
    return c[:, :3].astype(np.float64) / 255.0
