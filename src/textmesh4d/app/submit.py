"""From the page's inputs to a queued job: every check the CLI makes, before anything is queued.

A request is resolved into the run's full config (unknown ``--set`` keys, out-of-range values
and an empty prompt raise ConfigError), its priors' weights are checked (the models'
ModelNotAvailableError, naming the download command), an uploaded mesh is copied under the
runs folder with a generated name and read once (the CLI's one-line MeshError); only then is
a run directory made and the ``textmesh4d generate|animate`` command line queued.
"""

from __future__ import annotations

import re
import shutil
import time
import uuid
from pathlib import Path

from textmesh4d.app.config import AppConfig
from textmesh4d.app.jobs import Job, JobQueue
from textmesh4d.app.runs import child_run, read_json, run_status
from textmesh4d.errors import ConfigError, MeshError, TextMesh4DError

UPLOAD_SUFFIXES = (".obj", ".ply", ".glb", ".gltf")
"""Mesh files Animate accepts."""
UPLOADS_DIR = "uploads"
"""Folder of the runs folder that keeps uploaded meshes (generated names)."""


def parse_overrides(text: str | None) -> list[str]:
    """``key=value`` overrides from the advanced box: one per line (blank lines, ``#`` comments skipped)."""
    items = []
    for line in (text or "").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            if line.startswith("--set "):
                line = line[len("--set ") :].strip()
            items.append(line)
    return items


def resolve_device(name: str) -> str:
    """``auto`` → ``cuda`` when CUDA is available, else ``cpu``; other names as given."""
    if name != "auto":
        return name
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def parse_clips(text: str | None) -> list:
    """The page's Clips box (one ``NAME=PROMPT`` a line; blank lines and ``#`` comments
    skipped) as checked :class:`~textmesh4d.pipeline.clips.ClipConfig` entries."""
    from textmesh4d.pipeline.clips import clips_from_options

    lines = [line.strip() for line in (text or "").splitlines()]
    lines = [line for line in lines if line and not line.startswith("#")]
    return clips_from_options(lines) if lines else []


def slug(prompt: str) -> str:
    """The CLI's run-name stem for ``prompt``."""
    return re.sub(r"[^a-z0-9]+", "-", prompt.lower()).strip("-")[:40] or "run"


class Submitter:
    """Turns the page's requests into jobs of ``queue`` writing under ``config.runs``."""

    def __init__(self, config: AppConfig, queue: JobQueue) -> None:
        self.config = config
        self.queue = queue
        self.runs = Path(config.runs)

    def _run_dir(self, prompt: str) -> Path:
        stem = f"{slug(prompt)}-{time.strftime('%Y%m%d-%H%M%S')}"
        path, n = self.runs / stem, 2
        while path.exists():
            path, n = self.runs / f"{stem}-{n}", n + 1
        return path

    def _resolve(self, preset, prompt, seed, frames, overrides, from_mesh=None, clips=()):
        from textmesh4d.config import validate
        from textmesh4d.pipeline import check_priors, resolve_config

        frames = frames or None  # 0 or blank: the preset's
        if clips and from_mesh is not None and not (prompt or "").strip():
            prompt = clips[0].prompt  # animate: the first clip's motion names the run

        cfg = resolve_config(
            preset,
            prompt=(prompt or "").strip(),
            seed=None if seed is None else int(seed),
            frames=None if frames is None else int(frames),
            from_mesh=from_mesh,
            overrides=[*self.config.default_overrides, *parse_overrides(overrides)],
        )
        if clips:
            cfg.clips = list(clips)
            validate(cfg)
        check_priors(cfg)  # missing weights: the models' message, before anything is queued
        return cfg

    @staticmethod
    def _options(cfg, seed, frames, overrides: list[str]) -> list[str]:
        argv = ["--preset", cfg.preset]
        for clip in cfg.clips:
            argv += ["--clip", f"{clip.name}={clip.prompt}"]
        if seed is not None:
            argv += ["--seed", str(int(seed))]
        if frames:
            argv += ["--frames", str(int(frames))]
        for item in overrides:
            argv += ["--set", item]
        return [*argv, "--quiet"]

    def generate(
        self,
        prompt: str,
        preset: str,
        seed=None,
        frames=None,
        overrides: str | None = None,
        clips: str | None = None,
    ) -> Job:
        """Queue ``textmesh4d generate`` for the page's inputs (``clips``: the Clips box,
        one ``NAME=PROMPT`` a line)."""
        cfg = self._resolve(preset, prompt, seed, frames, overrides, clips=parse_clips(clips))
        run = self._run_dir(cfg.prompt)
        items = [*self.config.default_overrides, *parse_overrides(overrides)]
        argv = ["generate", cfg.prompt, "--out", str(run), "--force"]
        argv += self._options(cfg, seed, frames, items)
        return self.queue.submit(run, argv, resolve_device(cfg.device), "generate")

    def store_upload(self, upload: str | Path, original_name: str | None = None) -> Path:
        """Copy an uploaded mesh to ``RUNS/uploads/<random>.<ext>``; refuse other types and sizes."""
        upload = Path(upload)
        name = original_name or upload.name
        suffix = Path(name).suffix.lower()
        if suffix not in UPLOAD_SUFFIXES:
            raise MeshError(
                f"{name}: not a mesh file Animate accepts ({', '.join(UPLOAD_SUFFIXES)})"
            )
        size = upload.stat().st_size
        if size > self.config.max_upload_mb * 1e6:
            raise MeshError(
                f"{name}: {size / 1e6:.3g} MB is over the upload limit of "
                f"{self.config.max_upload_mb:g} MB (textmesh4d app --max-upload-mb)"
            )
        folder = self.runs / UPLOADS_DIR
        folder.mkdir(parents=True, exist_ok=True)
        target = folder / f"{uuid.uuid4().hex}{suffix}"
        shutil.copyfile(upload, target)
        return target

    def animate(
        self,
        upload: str | Path | None,
        prompt: str,
        preset: str,
        seed=None,
        frames=None,
        overrides: str | None = None,
        original_name: str | None = None,
        clips: str | None = None,
    ) -> Job:
        """Queue ``textmesh4d animate`` for an uploaded mesh (read once here: bad files fail now)."""
        from textmesh4d.pipeline import load_user_mesh

        if upload is None:
            raise MeshError("choose a mesh file to animate (OBJ, PLY, GLB or glTF)")
        name = original_name or Path(upload).name
        stored = self.store_upload(upload, name)
        try:
            load_user_mesh(stored)
            cfg = self._resolve(
                preset, prompt, seed, frames, overrides, from_mesh=stored, clips=parse_clips(clips)
            )
        except TextMesh4DError as exc:
            stored.unlink(missing_ok=True)
            # the user knows the file by its own name, not the stored one
            raise type(exc)(str(exc).replace(str(stored), name)) from None
        except Exception as exc:  # a reader library's own error on a malformed file
            stored.unlink(missing_ok=True)
            raise MeshError(f"{name}: cannot read this mesh ({type(exc).__name__})") from None
        run = self._run_dir(cfg.prompt)
        items = [*self.config.default_overrides, *parse_overrides(overrides)]
        argv = ["animate", str(stored), cfg.prompt, "--out", str(run), "--force"]
        argv += self._options(cfg, seed, frames, items)
        return self.queue.submit(run, argv, resolve_device(cfg.device), "animate")

    def resume(self, name: str) -> Job:
        """Queue ``textmesh4d generate --resume`` for the interrupted run ``name``."""
        from textmesh4d.pipeline import CHECKPOINT_NAME

        run = child_run(self.runs, name)
        config = read_json(run / "config.json") if run is not None else None
        if run is None or config is None:
            raise ConfigError(f"{name or '(none)'}: not a run directory under {self.runs}")
        status = run_status(run, live=name in self.queue.live_runs())
        if status in ("queued", "running", "done"):
            raise ConfigError(f"{name} is {status}: there is nothing to resume")
        if not (run / CHECKPOINT_NAME).is_file():
            raise ConfigError(f"{name} has no checkpoint to resume from")
        argv = ["generate", "--resume", str(run), "--quiet"]
        device = resolve_device(str(config.get("device", "auto")))
        return self.queue.submit(run, argv, device, "resume")
