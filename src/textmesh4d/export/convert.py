"""Formats by file name: read any 4D mesh we write, write every format, convert between them.

=================  ==========================================  ===========================
format             path                                        read back
=================  ==========================================  ===========================
``glb``            ``<stem>.glb``                              yes
``usd``            ``<stem>.usd`` (also .usdc, .usda)          yes
``obj``            folder ``<stem>_obj/`` of frame_0000.obj …  yes (any folder of .obj)
``mp4``, ``gif``   ``<stem>.mp4``, ``<stem>.gif``              no (previews)
``png``            ``<stem>_sheet.png`` (contact sheet)        no (preview)
``glb-skinned``    ``<stem>_skinned.glb`` (a rig: skin, bones)  no (an approximation)
``usd-skel``       ``<stem>_skel.usd`` (a rig: UsdSkel)         no (an approximation)
``fbx``            ``<stem>.fbx`` (Blender's FBX exporter)      no (Blender reads it)
``abc``            ``<stem>.abc`` (Blender's Alembic exporter)  no (Blender reads it)
=================  ==========================================  ===========================

The two rig formats (:mod:`.rig`) share one skinning decomposition, whose sizes and
errors go to ``<stem>_rig.json``; they are not in :data:`FORMATS`, so only a caller that
names them writes them. ``fbx`` and ``abc`` need Blender (:mod:`.blender`) and are written
only when named: FBX from the skinned GLB when a rig is asked for (the armature, a take
per animation), else from the morph GLB (shape keys); Alembic from the morph GLB.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from textmesh4d.errors import ExportError
from textmesh4d.export.blender import Blender, blender_export, blender_exports, find_blender
from textmesh4d.export.gltf import read_glb, write_glb
from textmesh4d.export.obj_sequence import read_obj_sequence, write_obj_sequence
from textmesh4d.export.sequence import MeshSequence
from textmesh4d.export.usd import USD_SUFFIXES, read_usd, texture_path, write_usd
from textmesh4d.fileio import check_writable

if TYPE_CHECKING:  # the renderer loads only when a preview is written, Dem Bones for a rig
    from textmesh4d.export.preview import PreviewConfig
    from textmesh4d.export.rig import RigConfig

FORMATS = ("glb", "usd", "obj", "mp4", "gif", "png")
"""The formats :func:`write_all` writes by default, in the order it writes them."""
RIG_FORMATS = ("glb-skinned", "usd-skel")
"""The rig exports (skinning decomposition, :mod:`.rig`): written only when named."""
BLENDER_FORMATS = ("fbx", "abc")
"""Written by Blender's exporters (:mod:`.blender`): only when named."""
KNOWN_FORMATS = FORMATS + RIG_FORMATS + BLENDER_FORMATS
"""Every format :func:`write_all` knows."""
READABLE = "a .glb file, a .usd/.usdc/.usda file or a folder of .obj frames"


def output_path(folder: Path, fmt: str, stem: str) -> Path:
    """Where :func:`write_all` puts format ``fmt`` inside ``folder``."""
    names = {
        "glb": ".glb",
        "usd": ".usd",
        "obj": "_obj",
        "mp4": ".mp4",
        "gif": ".gif",
        "png": "_sheet.png",
        "glb-skinned": "_skinned.glb",
        "usd-skel": "_skel.usd",
        "fbx": ".fbx",
        "abc": ".abc",
    }
    if fmt not in names:
        raise ExportError(f"unknown export format {fmt!r}; choose from {', '.join(KNOWN_FORMATS)}")
    return folder / f"{stem}{names[fmt]}"


def read_sequence(path: str | Path) -> MeshSequence:
    """Read a 4D mesh from a .glb, a .usd/.usdc/.usda or a folder of OBJ frames."""
    path = Path(path)
    if path.is_dir():
        return read_obj_sequence(path)
    if not path.exists():
        raise ExportError(f"{path}: no such file or folder")
    suffix = path.suffix.lower()
    if suffix == ".glb":
        return read_glb(path)
    if suffix in USD_SUFFIXES:
        return read_usd(path)
    raise ExportError(f"{path}: cannot read {suffix or 'this'} files; give {READABLE}")


def write_sequence(
    sequence: MeshSequence, path: str | Path, *, force: bool = False, blender=None
) -> Path:
    """Write ``sequence`` in the format ``path`` names: .glb, .usd/.usdc/.usda, .mp4, .gif,
    .png (contact sheet), .fbx, .abc (Blender: ``blender`` a path or a found
    :class:`~.blender.Blender`), or a folder (no extension) of OBJ frames."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".fbx", ".abc"):
        check_writable(path, force)
        found = _blender(blender)
        with tempfile.TemporaryDirectory(prefix="textmesh4d-") as tmp:
            glb = write_glb(sequence, Path(tmp) / f"{path.stem}.glb")
            return blender_export(glb, path, force=force, blender=found)[0]
    if suffix == ".glb":
        return write_glb(sequence, path, force=force)
    if suffix in USD_SUFFIXES:
        return write_usd(sequence, path, force=force)
    if suffix in (".mp4", ".gif", ".png"):
        from textmesh4d.export.preview import write_contact_sheet, write_videos

        if suffix == ".png":
            return write_contact_sheet(sequence, path, force=force)
        return write_videos(sequence, [path], force=force)[0]
    if suffix == "" or path.is_dir():
        return write_obj_sequence(sequence, path, force=force)
    raise ExportError(
        f"{path}: unknown output format {suffix}; use .glb, .usd, .usdc, .usda, .mp4, .gif, .png, .fbx, .abc or a folder"
    )


def convert_sequence(
    src: str | Path,
    dst: str | Path,
    *,
    force: bool = False,
    fps: float | None = None,
    blender=None,
) -> Path:
    """Read ``src`` (:func:`read_sequence`) and write it to ``dst`` (:func:`write_sequence`).

    ``fps`` overrides the source's frame rate. A .glb into .fbx/.abc goes to Blender as it
    is (a skinned GLB stays a rig); ``blender`` as in :func:`write_sequence`.
    """
    src, dst = Path(src), Path(dst)
    if src.exists() and dst.exists() and src.resolve() == dst.resolve():
        raise ExportError(f"{dst}: the destination is the source")
    check_writable(dst, force)  # before the (possibly long) read
    if dst.suffix.lower() in (".fbx", ".abc"):
        blender = _blender(blender)  # before any work
        if src.suffix.lower() == ".glb" and src.is_file():
            return blender_export(src, dst, fps=fps, force=force, blender=blender)[0]
    sequence = read_sequence(src)
    if fps is not None:
        sequence = MeshSequence(sequence.mesh, sequence.frames, fps, sequence.normals)
    return write_sequence(sequence, dst, force=force, blender=blender)


def _blender(blender):
    """``blender`` when it is a found Blender, else the one :func:`.blender.find_blender` finds."""
    return blender if isinstance(blender, Blender) else find_blender(blender)


def write_all(
    sequence: MeshSequence,
    folder: str | Path,
    *,
    formats: Sequence[str] = FORMATS,
    force: bool = False,
    stem: str = "animation",
    preview: PreviewConfig | None = None,
    rig: RigConfig | None = None,
    blender=None,
) -> dict[str, Path]:
    """Write ``sequence`` into ``folder`` in each of ``formats`` (see the module table).

    Every output is checked before anything is written, so an existing file without
    ``force`` fails fast and leaves the folder as it was; so is Blender, for fbx and abc
    (``blender`` as in :func:`write_sequence`). The MP4 and GIF share one rendering pass;
    ``preview`` sets how previews are rendered; ``rig`` how the rig formats decompose the
    motion (one decomposition for both, and the FBX's armature). Returns {format: path}.
    """
    from textmesh4d.export.preview import write_contact_sheet, write_videos

    folder = Path(folder)
    unknown = [f for f in formats if f not in KNOWN_FORMATS]
    if unknown:
        raise ExportError(
            f"unknown export format {unknown[0]!r}; choose from {', '.join(KNOWN_FORMATS)}"
        )
    paths = {fmt: output_path(folder, fmt, stem) for fmt in KNOWN_FORMATS if fmt in formats}
    textured = sequence.mesh.texture is not None
    side_files = [texture_path(paths[f]) for f in ("usd", "usd-skel") if f in paths and textured]
    if any(f in paths for f in RIG_FORMATS):
        side_files.append(folder / f"{stem}_rig.json")
    for path in [*paths.values(), *side_files]:
        check_writable(path, force)
    if any(f in paths for f in BLENDER_FORMATS):
        blender = _blender(blender)
    folder.mkdir(parents=True, exist_ok=True)
    writers = {"glb": write_glb, "usd": write_usd, "obj": write_obj_sequence}
    for fmt, path in paths.items():
        if fmt in writers:
            writers[fmt](sequence, path, force=force)
    if "png" in paths:
        write_contact_sheet(sequence, paths["png"], config=preview, force=force)
    videos = [paths[f] for f in ("mp4", "gif") if f in paths]
    if videos:
        write_videos(sequence, videos, config=preview, force=force)
    rigged = {f: paths[f] for f in RIG_FORMATS if f in paths}
    solved = None
    if rigged:
        solved = write_rigs(sequence, rigged, rig, folder / f"{stem}_rig.json", force=force)
    if any(f in paths for f in BLENDER_FORMATS):
        write_blender_formats(sequence, paths, solved, blender, force=force)
    return paths


def write_blender_formats(sequence, paths: dict[str, Path], rig, blender, *, force=False):
    """Write ``paths``' fbx and abc with Blender from the GLBs in ``paths`` (written first),
    or from ones made for it: the skinned GLB of ``rig`` for the FBX when there is a rig."""
    from textmesh4d.export.gltf_skin import write_skinned_glb

    with tempfile.TemporaryDirectory(prefix="textmesh4d-") as tmp:
        morph = paths.get("glb")
        if morph is None:
            morph = write_glb(sequence, Path(tmp) / "morph.glb")
        skinned = paths.get("glb-skinned")
        if skinned is None and rig is not None:
            skinned = write_skinned_glb(sequence, rig, Path(tmp) / "skinned.glb")
        sources = {"fbx": skinned or morph, "abc": morph}
        pairs = [(sources[f], paths[f]) for f in BLENDER_FORMATS if f in paths]
        blender_exports(pairs, force=force, blender=blender)  # one Blender process


def write_rigs(
    sequence: MeshSequence,
    paths: dict[str, Path],
    config: RigConfig | None,
    summary: Path,
    *,
    force: bool = False,
):
    """Decompose ``sequence`` once and write it in each rig format of ``paths``
    (``glb-skinned``, ``usd-skel``) and its summary JSON at ``summary``; returns the rig."""
    from textmesh4d.export.gltf_skin import write_skinned_glb
    from textmesh4d.export.rig import rig_sequence, write_rig_json
    from textmesh4d.export.usd_skel import write_usd_skel

    for path in [*paths.values(), summary]:
        check_writable(path, force)
    rig = rig_sequence(sequence, config)
    writers = {"glb-skinned": write_skinned_glb, "usd-skel": write_usd_skel}
    for fmt, path in paths.items():
        writers[fmt](sequence, rig, path, force=force)
    write_rig_json(rig, summary, {f: p.name for f, p in paths.items()})
    return rig
