"""``textmesh4d blender install|check``: the Blender that writes FBX and Alembic."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

blender_app = typer.Typer(
    help="Blender for the FBX and Alembic exports: install its sidecar environment, check it.",
    no_args_is_help=True,
)

BlenderOption = Annotated[
    Path | None,
    typer.Option(
        "--blender",
        help="A Blender executable or a Python that imports bpy (default: $TEXTMESH4D_BLENDER, "
        "else the sidecar of `textmesh4d blender install`).",
    ),
]


def _describe(blender) -> str:
    kind = "Blender" if blender.kind == "blender" else "Python with bpy"
    return f"Blender {blender.version} ({kind}) at {blender.path}, found by {blender.source}"


@blender_app.command("install")
def install(
    python: Annotated[
        Path | None,
        typer.Option("--python", help="The Python the sidecar venv is made from (default: 3.11)."),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Make it again even if it works.")] = False,
) -> None:
    """Create the sidecar venv with bpy in the user's cache folder (skipped when it works)."""
    from textmesh4d.export.blender import install_sidecar, sidecar_dir

    typer.echo(f"sidecar: {sidecar_dir()}")
    blender = install_sidecar(python, force=force)
    typer.echo(_describe(blender))


@blender_app.command("check")
def check(blender: BlenderOption = None) -> None:
    """Say which Blender the FBX and Alembic exports use, its version and how it was found."""
    from textmesh4d.export.blender import find_blender

    typer.echo(_describe(find_blender(blender)))
