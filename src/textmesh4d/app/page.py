"""The Gradio page: Generate, Animate and Runs tabs above one job display.

Stable element ids (for tests and users' own automation): ``prompt``, ``preset``, ``seed``,
``frames``, ``generate``, ``stop``, ``progress`` (a text containing ``done`` when the job has
finished and ``failed: <error>`` when it failed), ``preview``, ``viewer``, ``downloads``,
``runs``; also ``overrides`` (the advanced ``--set`` box), ``clips`` (one ``NAME=PROMPT`` a
line: named clips), ``mesh``, ``animate-prompt`` and
``animate`` (Animate), ``run-choice``, ``open-run``, ``resume-run``, ``refresh-runs`` (Runs),
``sheet``, ``video``, ``metrics`` and ``priors-note``; ``window``, ``loop`` and ``seconds``
(the clip options ``--window``, ``--loop``, ``--seconds``, entered as overrides before the
advanced box's).

The page polls the job it follows every ``poll_seconds`` (a ``gr.Timer``) and reads only the
run directory (textmesh4d/app/runs.py); the job itself runs in a worker process.
"""

from __future__ import annotations

import html
import time
from pathlib import Path
from typing import Any

from textmesh4d.app.config import AppConfig
from textmesh4d.app.jobs import JobQueue
from textmesh4d.app.runs import (
    RunInfo,
    child_run,
    downloads,
    job_line,
    latest_preview,
    list_runs,
    metrics_summary,
    run_info,
)
from textmesh4d.app.submit import UPLOAD_SUFFIXES, Submitter
from textmesh4d.app.viewer import file_url, viewer_url
from textmesh4d.errors import TextMesh4DError

CSS = """
#runs table { width: 100%; border-collapse: collapse; }
#runs td, #runs th { padding: 4px 8px; border-bottom: 1px solid #ddd; text-align: left; }
#runs img { height: 56px; image-rendering: pixelated; }
#viewer iframe { width: 100%; height: 420px; border: 0; border-radius: 6px; background: #d8d8d8; }
"""

VIEWER_EMPTY = "<p>The animation plays here (drag to orbit) once a run is done.</p>"
"""What the viewer's place shows before a result."""


def priors_note(preset: str) -> str:
    """What the page says about the preset's priors (plainly, when their weights are random)."""
    from textmesh4d.pipeline import PIPELINE_PRESETS

    priors = PIPELINE_PRESETS[preset]().priors
    if priors.uses_random_weights:
        return (
            f"**Preset {preset}: the priors have tiny RANDOM weights.** Its runs go through "
            "every step of the pipeline, but their shape, texture and motion show the plumbing "
            "only, not the method's quality."
        )
    info = priors.describe()
    models = ", ".join(
        str(info[k]["model"]) for k in ("static_3d", "static_2d", "video") if k in info
    )
    return (
        f"Preset {preset}: {models}. The weights must be in the local Hugging Face cache "
        "(`textmesh4d models download`); a GPU is expected."
    )


def runs_table(infos: list[RunInfo]) -> str:
    """The Runs tab's table: thumbnail, prompt, status, preset, folder; newest first."""
    if not infos:
        return "<p>No runs yet.</p>"
    rows = []
    for info in infos:
        thumb = ""
        if info.sheet is not None:
            rel = info.sheet.relative_to(info.path).as_posix()
            thumb = f'<img src="{html.escape(file_url(info.name, rel)[1:])}" alt="">'
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(info.modified))
        rows.append(
            f'<tr data-run="{html.escape(info.name)}"><td>{thumb}</td>'
            f"<td>{html.escape(info.prompt)}</td><td class='status'>{html.escape(info.status)}</td>"
            f"<td>{html.escape(info.preset)} {html.escape(info.kind)}</td>"
            f"<td>{html.escape(info.name)}</td><td>{when}</td></tr>"
        )
    head = (
        "<tr><th></th><th>prompt</th><th>status</th><th>preset</th><th>run</th><th>time</th></tr>"
    )
    return f"<table>{head}{''.join(rows)}</table>"


def viewer_frame(run_dir: Path) -> str:
    """The embedded viewer for the run's GLB (an iframe of /viewer/<run>/), or a note."""
    glb = run_dir / "animation.glb"
    if not glb.is_file():
        return "<p>No animation.glb in this run yet.</p>"
    src = viewer_url(run_dir.name, "animation.glb") + f"&v={glb.stat().st_mtime_ns}"
    return f'<iframe src="{html.escape(src[1:])}" title="textmesh4d viewer"></iframe>'


def results(run_dir: Path) -> list[Any]:
    """Values of (viewer, sheet, video, metrics, downloads) for a finished run."""
    sheet = run_dir / "animation_sheet.png"
    video = run_dir / "animation.mp4"
    return [
        viewer_frame(run_dir),
        str(sheet) if sheet.is_file() else None,
        str(video) if video.is_file() else None,
        metrics_summary(run_dir),
        [str(p) for p in downloads(run_dir)] or None,
    ]


def build_page(config: AppConfig, queue: JobQueue, submitter: Submitter):
    """The gr.Blocks of the app (launch it with the allowed paths of textmesh4d/app/server.py)."""
    import gradio as gr

    from textmesh4d.pipeline import PIPELINE_PRESETS

    runs = Path(config.runs)
    keep = gr.skip

    def runs_updates() -> tuple[str, Any]:
        infos = list_runs(runs, queue.live_runs())
        return runs_table(infos), gr.Dropdown(choices=[i.name for i in infos])

    def cleared(line: str) -> list[Any]:
        return [line, None, VIEWER_EMPTY, None, None, None, None]

    def start(make) -> list[Any]:
        try:
            job = make()
        except TextMesh4DError as exc:
            return [{}, *cleared(f"failed: {exc}; nothing was queued")]
        line = job_line(job.run_dir, job.status, queue.position(job.id), job.device)
        return [{"job": job.id}, *cleared(line)]

    def on_generate(prompt, preset, seed, frames, overrides, window, loop, seconds, clips):
        return start(
            lambda: submitter.generate(
                prompt,
                preset,
                seed,
                frames,
                _with_clip(overrides, frames, window, loop, seconds),
                clips,
            )  # fmt: skip
        )

    def on_animate(upload, prompt, preset, seed, frames, overrides, window, loop, seconds, clips):
        name = Path(upload).name if upload else None
        return start(
            lambda: submitter.animate(
                upload,
                prompt,
                preset,
                seed,
                frames,
                _with_clip(overrides, frames, window, loop, seconds),
                name,
                clips=clips,
            )  # fmt: skip
        )

    def on_resume(name):
        return start(lambda: submitter.resume(name))

    def on_tick(state):
        job = queue.get(state.get("job", "")) if state else None
        if job is None:
            return [state, *(keep() for _ in range(7)), keep(), keep()]
        line = job_line(job.run_dir, job.status, queue.position(job.id), job.device)
        if job.stop_requested and job.status == "running":
            line = "stopping after this step: " + line.removeprefix("running: ")
        state = dict(state)
        shot = latest_preview(job.run_dir)
        preview = keep()
        if shot is not None and str(shot) != state.get("preview"):
            state["preview"], preview = str(shot), str(shot)
        if job.final and not state.get("shown"):
            state["shown"] = True
            table, choice = runs_updates()
            return [state, line, preview, *results(job.run_dir), table, choice]
        return [state, line, preview, *(keep() for _ in range(5)), keep(), keep()]

    def on_stop(state):
        job = queue.get(state.get("job", "")) if state else None
        if job is None:
            return "nothing to stop"
        what = queue.stop(job.id)
        return f"{job_line(job.run_dir, job.status, queue.position(job.id), job.device)} ({what})"

    def on_open(name):
        run = child_run(runs, name)
        info = run_info(run, name in queue.live_runs()) if run is not None else None
        if info is None:
            return [{}, *cleared(f"failed: {name or '(none)'} is not a run directory")]
        job = queue.job_for(info.path)
        if job is not None and not job.final:
            return [{"job": job.id}, *cleared(job_line(info.path, job.status))]
        line = f"{info.status}: {info.name}"
        if info.status == "done":
            line = job_line(info.path, "done")
        elif info.resumable:
            line += " (resumable: press Resume)"
        shot = latest_preview(info.path)
        state = {"run": info.name, "preview": str(shot) if shot else None}
        return [state, line, str(shot) if shot else None, *results(info.path)]

    with gr.Blocks(title="textmesh4d", analytics_enabled=False, delete_cache=(3600, 86400)) as page:
        gr.Markdown(
            "## textmesh4d\nType a prompt and watch it take shape: the static stage makes a "
            "textured mesh, the dynamic stage animates it, and the result plays below."
        )
        note = gr.Markdown(priors_note(config.preset), elem_id="priors-note")
        with gr.Row():
            preset = gr.Dropdown(
                list(PIPELINE_PRESETS), value=config.preset, label="Preset", elem_id="preset"
            )
            seed = gr.Number(0, precision=0, label="Seed", elem_id="seed")
            frames = gr.Number(
                0, precision=0, minimum=0, label="Frames (0: the preset's)", elem_id="frames"
            )
            seconds = gr.Number(
                0, minimum=0, label="Seconds at 24 fps (0: use Frames)", elem_id="seconds"
            )
            window = gr.Number(
                None, precision=0, minimum=0, label="Window (blank: the prior's)", elem_id="window"
            )
            loop = gr.Checkbox(False, label="Loop", elem_id="loop")
        with gr.Accordion("Advanced: --set overrides (one key=value per line)", open=False):
            overrides = gr.Textbox(
                lines=3,
                show_label=False,
                placeholder="dynamic.steps=100\nexport.formats=glb,usd,obj,mp4,png",
                elem_id="overrides",
            )
        with gr.Accordion("Clips: one NAME=PROMPT a line (a dynamic stage each)", open=False):
            clips = gr.Textbox(
                lines=3,
                show_label=False,
                placeholder="walk=a corgi walking\njump=a corgi jumping",
                elem_id="clips",
            )
        with gr.Tabs():
            with gr.Tab("Generate"):
                prompt = gr.Textbox(
                    label="Prompt", placeholder="a corgi wagging its tail", elem_id="prompt"
                )
                generate = gr.Button("Generate", variant="primary", elem_id="generate")
            with gr.Tab("Animate"):
                mesh = gr.File(
                    label=f"Mesh ({', '.join(UPLOAD_SUFFIXES)}; up to {config.max_upload_mb:g} MB)",
                    type="filepath",
                    elem_id="mesh",
                )
                motion = gr.Textbox(
                    label="Motion prompt", placeholder="a robot waving", elem_id="animate-prompt"
                )
                animate = gr.Button("Animate", variant="primary", elem_id="animate")
            with gr.Tab("Runs"):
                table = gr.HTML(elem_id="runs")
                with gr.Row():
                    choice = gr.Dropdown(
                        [], label="Run", elem_id="run-choice", scale=3, min_width=320
                    )
                    open_run = gr.Button("Open", elem_id="open-run")
                    resume_run = gr.Button("Resume", elem_id="resume-run")
                    refresh = gr.Button("Refresh", elem_id="refresh-runs")
        with gr.Row(equal_height=True):
            progress = gr.Textbox(
                label="Progress", interactive=False, elem_id="progress", scale=5, value="idle"
            )
            stop = gr.Button("Stop", variant="stop", elem_id="stop", scale=1, min_width=80)
        viewer = gr.HTML(VIEWER_EMPTY, elem_id="viewer")
        with gr.Row():
            preview = gr.Image(
                label="Latest preview",
                type="filepath",
                interactive=False,
                height=220,
                elem_id="preview",
            )
            sheet = gr.Image(
                label="Contact sheet",
                type="filepath",
                interactive=False,
                height=220,
                elem_id="sheet",
            )
            video = gr.Video(label="MP4", interactive=False, height=220, elem_id="video")
        with gr.Row():
            metrics = gr.JSON(label="Metrics", height=280, elem_id="metrics")
            files = gr.File(
                label="Downloads", file_count="multiple", interactive=False, elem_id="downloads"
            )
        state = gr.State({})
        timer = gr.Timer(config.poll_seconds)

        shown = [progress, preview, viewer, sheet, video, metrics, files]
        settings = [preset, seed, frames, overrides, window, loop, seconds, clips]
        generate.click(on_generate, [prompt, *settings], [state, *shown])
        prompt.submit(on_generate, [prompt, *settings], [state, *shown])
        animate.click(on_animate, [mesh, motion, *settings], [state, *shown])
        resume_run.click(on_resume, [choice], [state, *shown])
        open_run.click(on_open, [choice], [state, *shown])
        stop.click(on_stop, [state], [progress])
        timer.tick(on_tick, [state], [state, *shown, table, choice])
        preset.change(priors_note, [preset], [note])
        refresh.click(runs_updates, None, [table, choice])
        page.load(runs_updates, None, [table, choice])
    return page


def _with_clip(overrides, frames, window, loop, seconds) -> str:
    """The advanced box's text with the clip fields' overrides in front (one-line errors)."""
    from textmesh4d.dynamic.options import clip_overrides

    items = clip_overrides(
        "dynamic", "export",
        window=None if window is None or window == "" else int(window),
        loop=bool(loop), seconds=float(seconds) if seconds else None,
        frames_given=bool(frames),
    )  # fmt: skip
    return "\n".join([*items, overrides or ""])
