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

Several clips (:class:`~textmesh4d.export.clips.MeshClips`): the GLB, the rig formats and
the rig JSON and the FBX are shared (one GLB with an animation per clip, one skeleton and
skin, one FBX with a take per clip), the other formats are written per clip with stem ``<stem>_<clip>`` (``animation_walk.usd``,
``animation_walk.gif`` …). One clip writes the names of the table.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from textmesh4d.errors import ConfigError, ExportError
from textmesh4d.export.blender import Blender, blender_export, blender_exports, find_blender
from textmesh4d.export.clips import MeshClips
from textmesh4d.export.gltf import read_glb, read_glb_clips, write_glb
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
SHARED_FORMATS = ("glb", "glb-skinned", "usd-skel", "fbx")
"""Formats that hold every clip in one file; the others are written once per clip."""
KNOWN_FORMATS = FORMATS + RIG_FORMATS + BLENDER_FORMATS
"""Every format :func:`write_all` knows."""
READABLE = "a .glb file, a .usd/.usdc/.usda file or a folder of .obj frames"


def check_formats(formats: Sequence[str], blender: str | None = None) -> None:
    """A config's ``export.formats`` before any work: an unknown format, or fbx/abc with no
    Blender found (``blender`` as in :func:`.blender.find_blender`), is one ConfigError line."""
    unknown = [f for f in formats if f not in KNOWN_FORMATS]
    if unknown:
        raise ConfigError(
            f"export.formats: unknown format {unknown[0]!r} (known: {', '.join(KNOWN_FORMATS)})"
        )
    if any(f in BLENDER_FORMATS for f in formats):
        find_blender(blender or None)  # one line naming the ways to get one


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


def read_clips(path: str | Path) -> MeshClips:
    """Read every clip of a .glb (:func:`~textmesh4d.export.gltf.read_glb_clips`); other
    formats hold one clip, read as :func:`read_sequence` reads it."""
    path = Path(path)
    if path.suffix.lower() == ".glb" and path.is_file():
        return read_glb_clips(path)
    return MeshClips.of(read_sequence(path))


def write_sequence(
    sequence: MeshSequence | MeshClips, path: str | Path, *, force: bool = False, blender=None
) -> Path:
    """Write ``sequence`` in the format ``path`` names: .glb, .usd/.usdc/.usda, .mp4, .gif,
    .png (contact sheet), .fbx, .abc (Blender: ``blender`` a path or a found
    :class:`~.blender.Blender`), or a folder (no extension) of OBJ frames. Clips are kept
    by .glb, .fbx and .abc (one Alembic file per clip); the other formats take one clip."""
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
    """Read ``src`` (:func:`read_clips`) and write it to ``dst`` (:func:`write_sequence`).

    ``fps`` overrides the source's frame rate. A source with several clips keeps them all
    in a .glb, .fbx or .abc destination; other formats hold one clip, so they get the first
    (a warning names the others). A .glb into .fbx/.abc goes to Blender as it is (a skinned
    GLB stays a rig); ``blender`` as in :func:`write_sequence`.
    """
    import warnings

    src, dst = Path(src), Path(dst)
    if src.exists() and dst.exists() and src.resolve() == dst.resolve():
        raise ExportError(f"{dst}: the destination is the source")
    check_writable(dst, force)  # before the (possibly long) read
    if dst.suffix.lower() in (".fbx", ".abc"):
        blender = _blender(blender)  # before any work
        if src.suffix.lower() == ".glb" and src.is_file():
            return blender_export(src, dst, fps=fps, force=force, blender=blender)[0]
    clips = read_clips(src)
    if fps is not None:
        clips = MeshClips(
            {
                name: MeshSequence(seq.mesh, seq.frames, fps, seq.normals, loop=seq.loop)
                for name, seq in clips.items()
            }
        )
    if dst.suffix.lower() in (".glb", ".fbx", ".abc"):
        return write_sequence(clips, dst, force=force, blender=blender)
    if not clips.single:
        warnings.warn(
            f"{dst}: {dst.suffix or 'an OBJ folder'} holds one clip; writing "
            f"{clips.names[0]!r}, not {', '.join(clips.names[1:])}",
            stacklevel=2,
        )
    return write_sequence(clips.first, dst, force=force)


def _blender(blender):
    """``blender`` when it is a found Blender, else the one :func:`.blender.find_blender` finds."""
    return blender if isinstance(blender, Blender) else find_blender(blender)


def write_all(
    animation: MeshSequence | MeshClips,
    folder: str | Path,
    *,
    formats: Sequence[str] = FORMATS,
    force: bool = False,
    stem: str = "animation",
    preview: PreviewConfig | None = None,
    rig: RigConfig | None = None,
    blender=None,
) -> dict[str, Path]:
    """Write a sequence (or a set of clips) into ``folder`` in each of ``formats`` (see the
    module table).

    Every output is checked before anything is written, so an existing file without
    ``force`` fails fast and leaves the folder as it was; so is Blender, for fbx and abc
    (``blender`` as in :func:`write_sequence`). The MP4 and GIF share one rendering pass; ``preview`` sets how previews are rendered; ``rig`` how the rig formats
    decompose the motion (one decomposition for both and the FBX's armature, over every
    clip's frames). Returns
    {format: path}; with several clips the per-clip formats are keyed ``"usd:walk"`` ….
    """
    from textmesh4d.export.preview import write_contact_sheet, write_videos

    folder = Path(folder)
    unknown = [f for f in formats if f not in KNOWN_FORMATS]
    if unknown:
        raise ExportError(
            f"unknown export format {unknown[0]!r}; choose from {', '.join(KNOWN_FORMATS)}"
        )
    clips = MeshClips.of(animation)
    # clip name → (its files' stem, its key suffix in the returned dict)
    per_clip = {name: (f"{stem}_{name}", f":{name}") for name in clips}
    if clips.single:
        per_clip = {name: (stem, "") for name in clips}
    paths: dict[str, Path] = {}
    for fmt in (f for f in KNOWN_FORMATS if f in formats):
        if fmt in SHARED_FORMATS:
            paths[fmt] = output_path(folder, fmt, stem)
        else:
            for clip_stem, key in per_clip.values():
                paths[fmt + key] = output_path(folder, fmt, clip_stem)
    textured = clips.mesh.texture is not None
    usd_like = [k for k in paths if k.split(":")[0] in ("usd", "usd-skel")]
    side_files = [texture_path(paths[k]) for k in usd_like if textured]
    if any(f in paths for f in RIG_FORMATS):
        side_files.append(folder / f"{stem}_rig.json")
    every = [*paths.values(), *side_files]
    if len(set(every)) != len(every):
        raise ExportError("two exports would share a file name; rename the clips")
    for path in every:
        check_writable(path, force)
    if any(k.split(":")[0] in BLENDER_FORMATS for k in paths):
        blender = _blender(blender)
    folder.mkdir(parents=True, exist_ok=True)
    if "glb" in paths:
        write_glb(animation, paths["glb"], force=force)
    writers = {"usd": write_usd, "obj": write_obj_sequence}
    for name, (_, key) in per_clip.items():
        sequence = clips[name]
        for fmt, writer in writers.items():
            if fmt + key in paths:
                writer(sequence, paths[fmt + key], force=force)
        if "png" + key in paths:
            write_contact_sheet(sequence, paths["png" + key], config=preview, force=force)
        videos = [paths[f + key] for f in ("mp4", "gif") if f + key in paths]
        if videos:
            write_videos(sequence, videos, config=preview, force=force)
    rigged = {f: paths[f] for f in RIG_FORMATS if f in paths}
    solved = None
    if rigged:
        solved = write_rigs(animation, rigged, rig, folder / f"{stem}_rig.json", force=force)
    blended = {f: output_path(folder, f, stem) for f in BLENDER_FORMATS if f in formats}
    if blended:
        write_blender_formats(animation, paths, blended, solved, blender, force=force)
    return paths


def write_blender_formats(
    animation: MeshSequence | MeshClips,
    paths: dict[str, Path],
    outputs: dict[str, Path],
    rig,
    blender,
    *,
    force: bool = False,
) -> None:
    """Write ``outputs``' fbx and abc (``<stem>.abc`` splits into ``<stem>_<clip>.abc`` for
    several clips) with Blender, in one process, from the GLBs in ``paths`` (written
    first) or from ones made for it: the skinned GLB of ``rig`` for the FBX when there is
    a rig."""
    from textmesh4d.export.gltf_skin import write_skinned_glb

    with tempfile.TemporaryDirectory(prefix="textmesh4d-") as tmp:
        morph = paths.get("glb")
        if morph is None:
            morph = write_glb(animation, Path(tmp) / "morph.glb")
        skinned = paths.get("glb-skinned")
        if skinned is None and rig is not None:
            skinned = write_skinned_glb(animation, rig, Path(tmp) / "skinned.glb")
        sources = {"fbx": skinned or morph, "abc": morph}
        pairs = [(sources[f], out) for f, out in outputs.items()]
        blender_exports(pairs, force=force, blender=blender)


def write_rigs(
    animation: MeshSequence | MeshClips,
    paths: dict[str, Path],
    config: RigConfig | None,
    summary: Path,
    *,
    force: bool = False,
):
    """Decompose ``animation`` once (every clip's frames together) and write it in each rig
    format of ``paths`` (``glb-skinned``, ``usd-skel``) and its summary JSON at
    ``summary`` (with the error per clip); returns the rig."""
    from textmesh4d.export.gltf_skin import write_skinned_glb
    from textmesh4d.export.rig import rig_clips, write_rig_json
    from textmesh4d.export.usd_skel import write_usd_skel

    for path in [*paths.values(), summary]:
        check_writable(path, force)
    rig = rig_clips(MeshClips.of(animation), config)
    writers = {"glb-skinned": write_skinned_glb, "usd-skel": write_usd_skel}
    for fmt, path in paths.items():
        writers[fmt](animation, rig, path, force=force)
    write_rig_json(rig, summary, {f: p.name for f, p in paths.items()})
    return rig
