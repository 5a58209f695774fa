"""The ``textmesh4d`` command.

Each sub-command is a thin typed wrapper: it parses options, calls the component that
does the work, and turns any :class:`~textmesh4d.errors.TextMesh4DError` into one line
on stderr and a non-zero exit code.
"""

from __future__ import annotations

import sys
from pathlib import Path  # noqa: F401
from typing import Annotated, Optional  # noqa: F401  (typer reads these annotations)

import typer

from textmesh4d.errors import TextMesh4DError

app = typer.Typer(
    name="textmesh4d",
    help="Text-to-4D mesh generation: animated, textured triangle meshes from a prompt.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# --- mesh-info (geometry) ---

# --- convert, view (export) ---

# --- demo, fit (dynamic) ---

# --- models, animate (guidance) ---

# --- generate (pipeline) ---


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    try:
        app(args=argv, standalone_mode=False)
    except TextMesh4DError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except typer.Abort:
        print("aborted", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # click usage errors carry their own exit code
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            return exc.exit_code
        if isinstance(exc, click.exceptions.Exit):
            return exc.exit_code
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())

