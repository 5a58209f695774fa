"""Formats by file name: read any 4D mesh we write, write every format, convert between them.

=================  ==========================================  ===========================
format             path                                        read back
=================  ==========================================  ===========================
``glb``            ``<stem>.glb``                              yes
``usd``            ``<stem>.usd`` (also .usdc, .usda)          yes
``obj``            folder ``<stem>_obj/`` of frame_0000.obj …  yes (any folder of .obj)
``mp4``, ``gif``   ``<stem>.mp4``, ``<stem>.gif``              no (previews)
``png``            ``<stem>_sheet.png`` (contact sheet)        no (preview)
=================  ==========================================  ===========================
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from textmesh4d.errors import ExportError
from textmesh4d.export.gltf import read_glb, write_glb
from textmesh4d.export.obj_sequence import read_obj_sequence, write_obj_sequence
from textmesh4d.export.sequence import MeshSequence
from textmesh4d.export.usd import USD_SUFFIXES, read_usd, texture_path, write_usd
from textmesh4d.fileio import check_writable

if TYPE_CHECKING:  # the renderer loads only when a preview is written
    from textmesh4d.export.preview import PreviewConfig

FORMATS = ("glb", "usd", "obj", "mp4", "gif", "png")
"""Every format :func:`write_all` knows, in the order it writes them."""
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
    }
    if fmt not in names:
        raise ExportError(f"unknown export format {fmt!r}; choose from {', '.join(FORMATS)}")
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


def write_sequence(sequence: MeshSequence, path: str | Path, *, force: bool = False) -> Path:
    """Write ``sequence`` in the format ``path`` names: .glb, .usd/.usdc/.usda, .mp4, .gif,
    .png (contact sheet), or a folder (no extension) of OBJ frames."""
    path = Path(path)
    suffix = path.suffix.lower()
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
        f"{path}: unknown output format {suffix}; use .glb, .usd, .usdc, .usda, .mp4, .gif, .png or a folder"
    )


def convert_sequence(
    src: str | Path, dst: str | Path, *, force: bool = False, fps: float | None = None
) -> Path:
    """Read ``src`` (:func:`read_sequence`) and write it to ``dst`` (:func:`write_sequence`).

    ``fps`` overrides the source's frame rate.
    """
    src, dst = Path(src), Path(dst)
    if src.exists() and dst.exists() and src.resolve() == dst.resolve():
        raise ExportError(f"{dst}: the destination is the source")
    check_writable(dst, force)  # before the (possibly long) read
    sequence = read_sequence(src)
    if fps is not None:
        sequence = MeshSequence(sequence.mesh, sequence.frames, fps, sequence.normals)
    return write_sequence(sequence, dst, force=force)


def write_all(
    sequence: MeshSequence,
    folder: str | Path,
    *,
    formats: Sequence[str] = FORMATS,
    force: bool = False,
    stem: str = "animation",
    preview: PreviewConfig | None = None,
) -> dict[str, Path]:
    """Write ``sequence`` into ``folder`` in each of ``formats`` (see the module table).

    Every output is checked before anything is written, so an existing file without
    ``force`` fails fast and leaves the folder as it was. The MP4 and GIF share one
    rendering pass; ``preview`` sets how previews are rendered. Returns {format: path}.
    """
    from textmesh4d.export.preview import write_contact_sheet, write_videos

    folder = Path(folder)
    unknown = [f for f in formats if f not in FORMATS]
    if unknown:
        raise ExportError(f"unknown export format {unknown[0]!r}; choose from {', '.join(FORMATS)}")
    paths = {fmt: output_path(folder, fmt, stem) for fmt in FORMATS if fmt in formats}
    side_files = (
        [texture_path(paths["usd"])] if "usd" in paths and sequence.mesh.texture is not None else []
    )
    for path in [*paths.values(), *side_files]:
        check_writable(path, force)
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
    return paths
