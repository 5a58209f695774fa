"""The ``textmesh4d`` command.

Each sub-command is a thin typed wrapper: it parses options, calls the component that
does the work, and turns any :class:`~textmesh4d.errors.TextMesh4DError` into one line
on stderr and a non-zero exit code.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path  # noqa: F401
from typing import Annotated, Optional  # noqa: F401  (typer reads these annotations)

import typer

from textmesh4d.errors import StorageError, TextMesh4DError, is_interrupt

app = typer.Typer(
    name="textmesh4d",
    help="Text-to-4D mesh generation: animated, textured triangle meshes from a prompt.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """Text-to-4D mesh generation: animated, textured triangle meshes from a prompt."""


# --- mesh-info (geometry) ---


@app.command("mesh-info")
def mesh_info(
    path: Annotated[Path, typer.Argument(help="Mesh file: OBJ, PLY, STL, OFF, GLB or glTF.")],
    json_output: Annotated[
        bool, typer.Option("--json", help="Print the summary as one JSON object.")
    ] = False,
) -> None:
    """Load a mesh, validate and repair it, and print what was found."""
    import json
    import warnings

    from textmesh4d.geometry.mesh import load_mesh, mesh_summary

    with warnings.catch_warnings():
        # the warnings are in the summary; printing them twice helps nobody
        warnings.simplefilter("ignore")
        summary = mesh_summary(load_mesh(path))
    if json_output:
        typer.echo(json.dumps(summary, indent=2))
        return
    fmt = lambda xs: "(" + ", ".join(f"{x:.6g}" for x in xs) + ")"  # noqa: E731
    texture = "no" if summary["texture"] is None else "{}x{}".format(*summary["texture"])
    rows = [
        ("file", summary["source"]),
        ("vertices", summary["vertices"]),
        ("faces", summary["faces"]),
        ("components", summary["components"]),
        ("boundary loops", summary["boundary_loops"]),
        ("non-manifold edges", summary["non_manifold_edges"]),
        ("degenerate faces removed", summary["degenerate_faces_removed"]),
        ("duplicate faces removed", summary["duplicate_faces_removed"]),
        ("duplicate vertices merged", summary["duplicate_vertices_merged"]),
        ("unreferenced vertices removed", summary["unreferenced_vertices_removed"]),
        ("uvs", summary["uvs"] or "no"),
        ("texture", texture),
        ("vertex colors", "yes" if summary["vertex_colors"] else "no"),
        ("bbox min", fmt(summary["bbox_min"])),
        ("bbox max", fmt(summary["bbox_max"])),
        ("bbox size", fmt(summary["bbox_size"])),
    ]
    rows += [("warning", w) for w in summary["warnings"]]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        typer.echo(f"{key + ':':<{width + 1}} {value}")


# --- convert, view (export) ---
from textmesh4d.export.blender_cli import BlenderOption, blender_app  # noqa: E402


@app.command("convert")
def convert(
    src: Annotated[
        Path, typer.Argument(help="A .glb, a .usd/.usdc/.usda, or a folder of OBJ frames.")
    ],
    dst: Annotated[
        Path,
        typer.Argument(
            help="Output: .glb, .usd/.usdc/.usda, .mp4/.gif (preview), .png (contact sheet), "
            ".fbx/.abc (Blender), or a folder (OBJ frames)."
        ),
    ],
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing output.")] = False,
    fps: Annotated[
        float | None,
        typer.Option("--fps", help="Frame rate of the output (default: the source's)."),
    ] = None,
    blender: BlenderOption = None,
) -> None:
    """Convert a 4D mesh between formats, chosen by the destination's extension."""
    from textmesh4d.export.convert import convert_sequence

    out = convert_sequence(src, dst, force=force, fps=fps, blender=blender)
    typer.echo(f"wrote {out}")


@app.command("view")
def view(
    path: Annotated[Path, typer.Argument(help="A .glb file, or a folder holding .glb files.")],
    port: Annotated[int, typer.Option("--port", help="Port on 127.0.0.1 (0: any free port).")] = 0,
    open_browser: Annotated[
        bool, typer.Option("--open", help="Open the page in the default browser.")
    ] = False,
    viewer_dir: Annotated[
        Path | None,
        typer.Option("--viewer-dir", help="The viewer page's folder (default: the installed one)."),
    ] = None,
) -> None:
    """Serve a local page that plays an animated GLB (only that folder is served); Ctrl-C stops it."""
    import webbrowser

    from textmesh4d.export.viewer_server import ViewerServer

    with ViewerServer(path, port=port, viewer_dir=viewer_dir) as server:
        typer.echo(f"viewer at {server.url} (Ctrl-C to stop)")
        if open_browser:
            webbrowser.open(server.url)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            typer.echo("stopped")


# --- blender (export; FBX and Alembic) ---
app.add_typer(blender_app, name="blender")


# --- rig (export; Dem Bones is imported only when it runs) ---
from textmesh4d.export.rig_cli import rig_command  # noqa: E402

app.command("rig")(rig_command)


# --- demo, fit (dynamic) ---

# Options shared by the demo and fit jobs.
StepsOption = Annotated[
    int | None, typer.Option("--steps", help="Optimization steps (default 300).")
]
ResolutionOption = Annotated[
    int | None, typer.Option("--resolution", help="Training render size in pixels (default 64).")
]
SeedOption = Annotated[
    int | None, typer.Option("--seed", help="Seed of camera draws, samples and noise.")
]
ForceRunOption = Annotated[
    bool, typer.Option("--force", help="Reuse a non-empty run directory, replacing its files.")
]
ThreadsOption = Annotated[
    int | None,
    typer.Option(
        "--threads",
        help="CPU threads for torch and the renderer's views (default: torch's; 1 suits a "
        "busy machine).",
    ),
]
QuietOption = Annotated[bool, typer.Option("--quiet", help="No progress bar.")]

# Clip options of demo, fit, generate and animate (textmesh4d.dynamic.options).
WindowOption = Annotated[
    int | None,
    typer.Option(
        "--window",
        help="Frames W each step scores (default: the prior's native count, or L if smaller; "
        "0: all frames).",
    ),
]
LoopOption = Annotated[
    bool, typer.Option("--loop", help="The animation is a seamless cycle (frame L-1 leads to 0).")
]
SecondsOption = Annotated[
    float | None,
    typer.Option("--seconds", help="Clip length in seconds: L = round(seconds x fps) frames."),
]
FpsOption = Annotated[
    float | None, typer.Option("--fps", help="Frames per second of --seconds and the exports (24).")
]


def _dynamic_overrides(cfg, steps, frames, resolution, seed, overrides):
    """``cfg`` (DemoConfig or FitConfig) with the command's options and ``--set`` overrides applied."""
    from textmesh4d.config import apply_overrides

    items = [
        f"stage.{k}={v}"
        for k, v in (
            ("steps", steps),
            ("num_frames", frames),
            ("resolution", resolution),
            ("seed", seed),
        )
        if v is not None
    ]
    if seed is not None:
        items.append(f"guidance.seed={seed}")
    return apply_overrides(cfg, [*items, *(overrides or [])])


def _set_threads(threads: int | None) -> None:
    """Use ``threads`` CPU threads in torch (None: leave torch's default)."""
    if threads is not None:
        import torch

        torch.set_num_threads(max(1, threads))


@app.command("demo")
def demo(
    out: Annotated[
        Path | None, typer.Option("--out", help="Run directory (default: runs/demo-<date>-<time>).")
    ] = None,
    scene: Annotated[
        str, typer.Option("--scene", help="Built-in scene: flag, tube or flapping.")
    ] = "flag",
    steps: StepsOption = None,
    frames: Annotated[
        int | None, typer.Option("--frames", help="Animation frames L (default 12).")
    ] = None,
    resolution: ResolutionOption = None,
    seed: SeedOption = None,
    force: ForceRunOption = False,
    overrides: Annotated[
        list[str] | None,
        typer.Option(
            "--set", help="Config override key=value, e.g. stage.lambda_gsr=0.01 (repeatable)."
        ),
    ] = None,
    threads: ThreadsOption = None,
    quiet: QuietOption = False,
    window: WindowOption = None,
    loop: LoopOption = False,
    seconds: SecondsOption = None,
    fps: FpsOption = None,
    blender: BlenderOption = None,
) -> None:
    """Fit a built-in scene's motion (a waving flag by default) from its rendered views, on the CPU."""
    from textmesh4d.demo import DemoConfig, run_demo, viewing_hint
    from textmesh4d.dynamic.options import clip_overrides
    from textmesh4d.rundir import default_run_path

    _set_threads(threads)
    clip = clip_overrides(
        "stage", "export", window=window, loop=loop, seconds=seconds, fps=fps,
        frames_given=frames is not None,
    )  # fmt: skip
    cfg = _dynamic_overrides(
        DemoConfig(),
        steps,
        frames,
        resolution,
        seed,
        [f"scene={scene}", *clip, *_blender_set(blender), *(overrides or [])],
    )
    out = out or default_run_path("demo")
    job = run_demo(cfg, out, force=force, progress=not quiet)
    typer.echo(viewing_hint(job))


@app.command("fit")
def fit(
    mesh: Annotated[
        Path, typer.Argument(help="The canonical mesh (OBJ, PLY, GLB...; textured is best).")
    ],
    reference_dir: Annotated[
        Path,
        typer.Argument(
            help="Folder of view{v:02d}_frame{i:04d}.png images and cameras.json (docs/dynamic.md)."
        ),
    ],
    out: Annotated[
        Path | None, typer.Option("--out", help="Run directory (default: runs/fit-<date>-<time>).")
    ] = None,
    steps: StepsOption = None,
    resolution: ResolutionOption = None,
    seed: SeedOption = None,
    force: ForceRunOption = False,
    overrides: Annotated[
        list[str] | None,
        typer.Option(
            "--set", help="Config override key=value, e.g. stage.lr_jacobians=0.02 (repeatable)."
        ),
    ] = None,
    threads: ThreadsOption = None,
    quiet: QuietOption = False,
    window: WindowOption = None,
    loop: LoopOption = False,
    seconds: SecondsOption = None,
    fps: FpsOption = None,
    blender: BlenderOption = None,
) -> None:
    """Fit the motion of MESH to reference videos with known cameras (REFERENCE_DIR)."""
    from textmesh4d.demo import FitConfig, run_fit, viewing_hint
    from textmesh4d.dynamic.options import DEFAULT_FPS, clip_overrides, frames_for_seconds
    from textmesh4d.rundir import default_run_path

    _set_threads(threads)
    clip = clip_overrides("stage", "export", window=window, loop=loop, seconds=seconds, fps=fps)
    cfg = _dynamic_overrides(
        FitConfig(),
        steps,
        None,
        resolution,
        seed,
        [*clip, *_blender_set(blender), *(overrides or [])],
    )
    # the reference folder fixes L: --seconds must agree with it
    expected = None if seconds is None else frames_for_seconds(seconds, fps or DEFAULT_FPS)
    out = out or default_run_path("fit")
    job = run_fit(
        mesh, reference_dir, cfg, out, force=force, progress=not quiet, expected_frames=expected
    )
    typer.echo(viewing_hint(job))


# --- models, animate (guidance) ---
models_app = typer.Typer(
    help="Pretrained models of the priors: list, download, check (Hugging Face cache).",
    no_args_is_help=True,
)
app.add_typer(models_app, name="models")


def _model_targets(ids: list[str] | None, preset: str | None) -> list[tuple[str, str | None]]:
    from textmesh4d.guidance.models import KNOWN_MODELS, find_spec
    from textmesh4d.guidance.presets import get_preset, preset_models

    if ids:
        return [(i, spec.filename if (spec := find_spec(i)) else None) for i in ids]
    if preset:
        return preset_models(get_preset(preset))
    return [(s.id, s.filename) for s in KNOWN_MODELS]


@models_app.command("list")
def models_list(
    preset: Annotated[
        str | None,
        typer.Option(help="Only the models of this preset (paper, paper-lowvram, ...)."),
    ] = None,
) -> None:
    """Known models, what uses them, and whether they are in the local cache."""
    from textmesh4d.guidance.models import check_model, find_spec, hub_cache_dir
    from textmesh4d.guidance.presets import PRESETS, get_preset, preset_models

    users = {name: preset_models(get_preset(name)) for name in PRESETS}
    typer.echo(f"Hugging Face cache: {hub_cache_dir()}")
    for source, filename in _model_targets(None, preset):
        spec = find_spec(source)
        status = check_model(source, filename)
        used = [name for name, models in users.items() if (source, filename) in models]
        mark = "cached " if status.available else "missing"
        name = f"{source}/{filename}" if filename else source
        size = f"~{spec.size_gb:.1f} GB" if spec else ""
        typer.echo(
            f"{mark}  {name}  {size}  [{', '.join(used) or 'optional'}]  {spec.purpose if spec else ''}"
        )
    if preset and not users.get(preset):
        typer.echo(f"preset {preset} needs no downloaded models (random-weight priors)")


@models_app.command("download")
def models_download(
    ids: Annotated[
        list[str] | None, typer.Argument(help="Hub ids to fetch (default: the preset's models).")
    ] = None,
    preset: Annotated[
        str, typer.Option(help="Fetch every model of this preset when no id is given.")
    ] = "paper",
) -> None:
    """Fetch models into the Hugging Face cache (needs a network)."""
    from textmesh4d.guidance.models import PIPELINE_PATTERNS, download_model, find_spec

    for source, filename in _model_targets(ids, preset):
        spec = find_spec(source)
        patterns = spec.patterns if spec else PIPELINE_PATTERNS
        typer.echo(f"downloading {source}{'/' + filename if filename else ''} ...")
        path = download_model(source, filename, patterns)
        typer.echo(f"  -> {path}")


@models_app.command("check")
def models_check(
    ids: Annotated[
        list[str] | None,
        typer.Argument(help="Hub ids or local paths to check (default: the preset's)."),
    ] = None,
    preset: Annotated[
        str, typer.Option(help="Check every model of this preset when no id is given.")
    ] = "paper",
) -> None:
    """Check offline that models are usable; exit non-zero naming the first missing one."""
    from textmesh4d.guidance.models import check_model, ensure_available

    targets = _model_targets(ids, preset)
    if not targets:
        typer.echo(f"preset {preset} needs no downloaded models (random-weight priors)")
    for source, filename in targets:
        status = check_model(source, filename)
        typer.echo(
            f"{'ok     ' if status.available else 'missing'}  {source}{'/' + filename if filename else ''}  {status.location}"
        )
    ensure_available(targets)


@app.command("doctor")
def doctor(
    preset: Annotated[str, typer.Option(help="The preset to check.")] = "paper",
    device: Annotated[str, typer.Option(help="auto, cpu, cuda or cuda:N.")] = "auto",
) -> None:
    """Can this machine run PRESET: device, memory, models, FLOPs and time; exit 0 go, 3 no-go."""
    from textmesh4d.doctor import detect_device, diagnose

    report = diagnose(preset, detect_device(device))
    typer.echo("\n".join(report.lines))
    raise typer.Exit(report.exit_code)


# --- generate (pipeline) ---


def _run_pipeline(
    prompt, mesh, out, preset, seed, frames, overrides, force, resume, quiet, clips,
    *, window, loop, seconds, fps, blender,
) -> None:  # fmt: skip
    """Shared body of ``generate`` and ``animate``: a new run, or ``--resume`` of an old one.

    ``clips``: the run's named clips (:func:`~textmesh4d.pipeline.clips.clips_from_options`);
    ``window``, ``loop``, ``seconds``, ``fps`` and ``blender``: their options, entered as
    overrides before ``--set``'s."""
    import re as _re

    from textmesh4d.config import validate
    from textmesh4d.errors import ConfigError
    from textmesh4d.pipeline import generate as _generate
    from textmesh4d.pipeline import resolve_config
    from textmesh4d.pipeline import resume as _resume
    from textmesh4d.rundir import default_run_path

    overrides = [
        *_pipeline_clip(window, loop, seconds, fps, frames, resume),
        *_blender_set(blender),
        *(overrides or []),
    ]
    if resume is not None:
        others = {"a prompt": prompt, "a mesh": mesh, "--out": out, "--seed": seed}
        others |= {"--frames": frames, "--set": overrides or None, "--force": force or None}
        others["--preset"] = None if preset == "paper" else preset
        others["--clip"] = list(clips) or None
        given = [name for name, value in others.items() if value is not None]
        if given:
            raise ConfigError(
                f"--resume continues a run with its own config; do not also give {given[0]}"
            )
        result = _resume(resume, progress=not quiet)
    else:
        if not prompt:
            raise ConfigError("give a prompt (or --resume RUN_DIR)")
        cfg = resolve_config(
            preset,
            prompt=prompt,
            seed=seed,
            frames=frames,
            from_mesh=mesh,
            overrides=overrides or [],
        )
        if clips:
            cfg.clips = list(clips)
            validate(cfg)
        from textmesh4d.doctor import detect_device, estimate_line
        from textmesh4d.pipeline import check_priors

        check_priors(cfg)  # missing weights fail first, as generate() would, before the count
        typer.echo(estimate_line(cfg, detect_device(cfg.device)), err=True)
        if out is None:
            slug = _re.sub(r"[^a-z0-9]+", "-", prompt.lower()).strip("-")[:40] or "run"
            out = default_run_path(slug)
        result = _generate(cfg, out, force=force, progress=not quiet)
    typer.echo(f"run directory: {result.run_dir}")
    for fmt, path in result.exports.items():
        typer.echo(f"  {fmt:4s} {path}")


_OUT = typer.Option("--out", help="Run directory (default: runs/<prompt>-<date>-<time>).")
_PRESET = typer.Option(
    "--preset",
    help="paper (the method's models and settings; GPU), paper-lowvram (paper with the memory "
    "levers on), paper-rehearsal (paper with full-size random weights: no downloads) or "
    "cpu-tiny (tiny random priors).",
)
_SEED = typer.Option("--seed", help="Seed of every random draw (stages and priors).")
_FRAMES = typer.Option("--frames", help="Animation frames L.")
_SET = typer.Option(
    "--set", help="Config override key=value, e.g. static.optim.steps=2000 (repeatable)."
)
_FORCE = typer.Option("--force", help="Reuse a non-empty run directory, replacing its files.")
_RESUME = typer.Option("--resume", help="Continue the run in RUN_DIR from its last checkpoint.")
_QUIET = typer.Option("--quiet", help="No progress bars.")
_CLIP = typer.Option(
    "--clip",
    help="A named clip NAME=PROMPT (repeatable): one dynamic stage per clip on the same mesh, "
    "all in one GLB (an animation each) and one rig.",
)
_CLIP_FRAMES = typer.Option("--clip-frames", help="NAME=N: frames of clip NAME (repeatable).")
_CLIP_SECONDS = typer.Option(
    "--clip-seconds", help="NAME=S: clip NAME lasts S seconds, round(S·fps) frames (repeatable)."
)
_CLIP_LOOP = typer.Option("--clip-loop", help="NAME: clip NAME is a loop (repeatable).")


def _clips(clip, clip_frames, clip_seconds, clip_loop) -> list:
    """The ClipConfigs of the clip options (checked; none without ``--clip``)."""
    if not (clip or clip_frames or clip_seconds or clip_loop):
        return []
    from textmesh4d.pipeline.clips import clips_from_options

    return clips_from_options(clip, clip_frames, clip_seconds, clip_loop)


@app.command("generate")
def generate(
    prompt: Annotated[str | None, typer.Argument(help="The text prompt.")] = None,
    out: Annotated[Path | None, _OUT] = None,
    preset: Annotated[str, _PRESET] = "paper",
    seed: Annotated[int | None, _SEED] = None,
    frames: Annotated[int | None, _FRAMES] = None,
    from_mesh: Annotated[
        Path | None, typer.Option("--from-mesh", help="Skip the static stage: animate this mesh.")
    ] = None,
    overrides: Annotated[list[str] | None, _SET] = None,
    force: Annotated[bool, _FORCE] = False,
    resume: Annotated[Path | None, _RESUME] = None,
    quiet: Annotated[bool, _QUIET] = False,
    window: WindowOption = None,
    loop: LoopOption = False,
    seconds: SecondsOption = None,
    fps: FpsOption = None,
    blender: BlenderOption = None,
    clip: Annotated[list[str] | None, _CLIP] = None,
    clip_frames: Annotated[list[str] | None, _CLIP_FRAMES] = None,
    clip_seconds: Annotated[list[str] | None, _CLIP_SECONDS] = None,
    clip_loop: Annotated[list[str] | None, _CLIP_LOOP] = None,
) -> None:
    """Text → animated textured mesh: static stage, dynamic stage, exports, in one run directory.

    With ``--clip NAME=PROMPT`` (repeatable) the prompt is the object's, and each clip is a
    dynamic stage of its own on the one mesh."""
    clips = _clips(clip, clip_frames, clip_seconds, clip_loop)
    _run_pipeline(
        prompt, from_mesh, out, preset, seed, frames, overrides, force, resume, quiet, clips,
        window=window, loop=loop, seconds=seconds, fps=fps, blender=blender,
    )  # fmt: skip


@app.command("animate")
def animate(
    mesh: Annotated[
        Path | None, typer.Argument(help="The mesh to animate (OBJ, GLB, PLY, ...).")
    ] = None,
    prompt: Annotated[str | None, typer.Argument(help="The motion, as a text prompt.")] = None,
    out: Annotated[Path | None, _OUT] = None,
    preset: Annotated[str, _PRESET] = "paper",
    seed: Annotated[int | None, _SEED] = None,
    frames: Annotated[int | None, _FRAMES] = None,
    overrides: Annotated[list[str] | None, _SET] = None,
    force: Annotated[bool, _FORCE] = False,
    resume: Annotated[Path | None, _RESUME] = None,
    quiet: Annotated[bool, _QUIET] = False,
    window: WindowOption = None,
    loop: LoopOption = False,
    seconds: SecondsOption = None,
    fps: FpsOption = None,
    blender: BlenderOption = None,
    clip: Annotated[list[str] | None, _CLIP] = None,
    clip_frames: Annotated[list[str] | None, _CLIP_FRAMES] = None,
    clip_seconds: Annotated[list[str] | None, _CLIP_SECONDS] = None,
    clip_loop: Annotated[list[str] | None, _CLIP_LOOP] = None,
) -> None:
    """Animate your own mesh with video score distillation (its texture, else vertex colors, else gray).

    ``--clip NAME=PROMPT`` (repeatable) instead of the prompt: one clip per motion."""
    clips = _clips(clip, clip_frames, clip_seconds, clip_loop)
    if clips and prompt is None:
        prompt = clips[0].prompt  # the run's prompt (its name, the CLIP score): the first clip's
    if resume is None and (mesh is None or not prompt):
        from textmesh4d.errors import ConfigError

        raise ConfigError('usage: textmesh4d animate MESH "prompt" (or --resume RUN_DIR)')
    _run_pipeline(
        prompt, mesh, out, preset, seed, frames, overrides, force, resume, quiet, clips,
        window=window, loop=loop, seconds=seconds, fps=fps, blender=blender,
    )  # fmt: skip


def _blender_set(blender: Path | None) -> list[str]:
    """``--blender PATH`` as the ``export.blender`` override (the fbx/abc exports' Blender)."""
    return [] if blender is None else [f"export.blender={blender}"]


def _pipeline_clip(window, loop, seconds, fps, frames, resume) -> list[str]:
    """The clip options of generate/animate as ``dynamic.*``/``export.fps`` overrides."""
    from textmesh4d.dynamic.options import clip_overrides

    return clip_overrides(
        "dynamic", "export", window=window, loop=loop, seconds=seconds, fps=fps,
        frames_given=frames is not None, resume=resume is not None,
    )  # fmt: skip


# --- app (the local web page; Gradio is imported only when it runs) ---
from textmesh4d.app.cli import app_command  # noqa: E402

app.command("app")(app_command)


# --- batch, report (batch; Ray and the pipeline are imported inside the commands) ---
from textmesh4d.batch.commands import batch_command, report_command  # noqa: E402

app.command("batch")(batch_command)
app.command("report")(report_command)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    # a user of the command wants the warning, not the source line that raised it
    print(f"warning: {message}", file=sys.stderr if file is None else file)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            result = app(args=argv, standalone_mode=False)
    except TextMesh4DError as exc:
        message = f"error: {exc}"
        if isinstance(exc, StorageError) and "continue with" not in message:
            message += "; fix that and run the command again"
        print(message, file=sys.stderr)
        return exc.exit_code
    except (typer.Abort, KeyboardInterrupt, SystemError) as exc:
        if isinstance(exc, SystemError) and not is_interrupt(exc):  # not Ctrl-C in a kernel
            raise
        print("interrupted", file=sys.stderr)
        return 130
    except typer.Exit as exc:
        return int(getattr(exc, "exit_code", 0) or 0)
    except Exception as exc:
        # Usage errors of typer's bundled click (and of click itself) know how to print
        # themselves and their exit code; anything else is a bug and keeps its traceback.
        show, code = getattr(exc, "show", None), getattr(exc, "exit_code", None)
        if callable(show) and isinstance(code, int):
            show()
            return code
        raise
    # standalone_mode=False returns the exit code of --help and of typer.Exit
    return result if isinstance(result, int) else 0


if __name__ == "__main__":
    sys.exit(main())
