"""``textmesh4d rig INPUT --out OUT``: a 4D mesh as a rigged character (skinned GLB or UsdSkel).

INPUT is a run directory (its ``animation.glb``, ``animation.usd`` or ``animation_obj/``),
an animated GLB, a USD file or a folder of OBJ frames; OUT's extension picks the format.
A GLB (or run) with several clips gives one skeleton and one skin for all of them, with an
animation per clip, and the error per clip.
The decomposition's sizes and errors are printed and written to ``OUT_STEM.json`` beside
OUT (``character.glb`` → ``character.json``), so several rigs can share a folder.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from textmesh4d.errors import ExportError

RUN_MARKERS = ("config.json", "metrics.json", "result.safetensors")
"""Files that make a folder a run directory."""
RUN_ANIMATIONS = (
    "animation.glb",
    "animation.usd",
    "animation.usdc",
    "animation.usda",
    "animation_obj",
)
"""What the rig reads from a run directory, first found first."""
OUTPUT_SUFFIXES = (".glb", ".usd", ".usda", ".usdc")


def summary_path_for(out: Path) -> Path:
    """Where the rig's report goes: named after OUT, beside it."""
    return out.with_name(f"{out.stem}.json")


def load_rig_input(path: Path):
    """The clips (:class:`~textmesh4d.export.clips.MeshClips`) of a run directory, an
    animation file or an OBJ folder (one clip unless a GLB holds several)."""
    from textmesh4d.export.convert import read_clips

    path = Path(path)
    if path.is_dir() and any((path / m).exists() for m in RUN_MARKERS):
        found = next((path / n for n in RUN_ANIMATIONS if (path / n).exists()), None)
        if found is None and (clips := _run_clip_files(path)):
            return clips
        if found is None:
            raise ExportError(
                f"{path}: a run directory with no {', '.join(RUN_ANIMATIONS[:2])} or "
                "animation_obj/ (export.formats must include glb, usd or obj)"
            )
        path = found
    return read_clips(path)


def _run_clip_files(run: Path):
    """The clips of a run with several and no ``animation.glb``: each clip's
    ``animation_<clip>.usd`` (or .usdc/.usda, or ``_obj/``), named as in its config.json;
    None for a run of one clip."""
    from textmesh4d.export.clips import MeshClips
    from textmesh4d.export.convert import read_sequence

    try:
        names = [c["name"] for c in json.loads((run / "config.json").read_text())["clips"]]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    sequences = {}
    for name in names:
        found = [run / f"animation_{name}{s}" for s in (".usd", ".usdc", ".usda", "_obj")]
        found = [f for f in found if f.exists()]
        if not found:
            return None
        sequences[name] = read_sequence(found[0])
    return MeshClips(sequences) if sequences else None


def rig_command(
    input: Annotated[
        Path,
        typer.Argument(
            metavar="INPUT",
            help="A run directory, an animated .glb, a .usd/.usdc/.usda, or a folder of OBJ frames.",
        ),
    ],
    out: Annotated[
        Path,
        typer.Option("--out", help="Output: .glb (glTF 2.0 skin) or .usd/.usda/.usdc (UsdSkel)."),
    ],
    bones: Annotated[
        int | None, typer.Option("--bones", help="Bones to solve for (default 16).")
    ] = None,
    max_influences: Annotated[
        int | None,
        typer.Option("--max-influences", help="Bones per vertex at most (default 4)."),
    ] = None,
    iterations: Annotated[
        int | None, typer.Option("--iterations", help="Dem Bones iterations (default 30).")
    ] = None,
    threads: Annotated[
        int | None,
        typer.Option("--threads", help="Solver threads (default: one per core)."),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite existing outputs.")] = False,
    json_output: Annotated[
        bool,
        typer.Option(
            "--json", help="Print the report's contents (OUT_STEM.json) instead of the summary."
        ),
    ] = False,
) -> None:
    """Decompose a 4D mesh into bones and write it as a skinned GLB or a UsdSkel animation."""
    import dataclasses

    from textmesh4d.config import validate
    from textmesh4d.export.rig import RigConfig, rig_clips, write_rig_json
    from textmesh4d.export.usd import texture_path
    from textmesh4d.fileio import check_writable

    suffix = out.suffix.lower()
    if suffix not in OUTPUT_SUFFIXES:
        raise ExportError(f"{out}: the rig is written as {', '.join(OUTPUT_SUFFIXES)}")
    given = {"bones": bones, "max_influences": max_influences, "iterations": iterations}
    given["threads"] = threads
    config = dataclasses.replace(RigConfig(), **{k: v for k, v in given.items() if v is not None})
    validate(config)
    summary_path = summary_path_for(out)
    for path in (out, summary_path):
        check_writable(path, force)
    sequence = load_rig_input(input)  # every clip
    if suffix != ".glb" and sequence.mesh.texture is not None:
        check_writable(texture_path(out), force)
    rig = rig_clips(sequence, config, progress=not json_output)
    if suffix == ".glb":
        from textmesh4d.export.gltf_skin import write_skinned_glb

        write_skinned_glb(sequence, rig, out, force=force)
    else:
        from textmesh4d.export.usd_skel import write_usd_skel

        write_usd_skel(sequence, rig, out, force=force)
    write_rig_json(rig, summary_path, {"rig": out.name})
    if json_output:
        typer.echo(json.dumps(json.loads(summary_path.read_text()), indent=2))
        return
    err = rig.error
    worst = max(range(len(err.max_per_frame)), key=err.max_per_frame.__getitem__)
    typer.echo(
        f"rig: {rig.num_bones} bones (of {config.bones} asked), {rig.max_influences} "
        f"influences, {rig.num_frames} frames, {rig.rest.shape[0]} vertices, {rig.seconds:.2f} s"
    )
    typer.echo(
        f"error: RMSE {100 * err.rmse:.3g} % of the bounding-box diagonal ({err.diagonal:.4g}), "
        f"max {100 * err.max:.3g} % (frame {worst})"
    )
    for name, clip in rig.clip_errors().items():
        typer.echo(
            f"  clip {name}: {clip['frames']} frames, RMSE {100 * clip['rmse']:.3g} %, "
            f"max {100 * clip['max']:.3g} %"
        )
    typer.echo(f"wrote {out} and {summary_path}")
