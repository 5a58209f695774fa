"""Jobs of a batch: prompt files, the shipped prompt sets, job names, a job's state on disk.

A prompt file is either text (one prompt a line; blank lines and lines starting with ``#``
skipped) or, when its name ends in ``.jsonl`` or ``.ndjson``, JSON Lines with one object a
line::

    {"prompt": "a corgi wagging its tail"}
    {"prompt": "a robot waving", "seed": 3, "frames": 16, "mesh": "robot.glb"}
    {"prompt": "a flag in the wind", "set": ["dynamic.steps=500"]}
    {"prompt": "a corgi", "clips": {"walk": "a corgi walking", "jump": "a corgi jumping"}}

``seed`` fixes that line's seed (otherwise each of ``--seeds``), ``frames`` the number of
frames, ``mesh`` makes it an ``animate`` job (a relative path is relative to the prompt
file's folder), ``set`` adds overrides after the command's ``--set``. ``window``, ``loop``
and ``seconds`` are ``--window``, ``--loop`` and ``--seconds`` (at 24 fps), entered as
overrides before the line's ``set``::

    {"prompt": "a bird flapping its wings", "seconds": 2, "window": 24, "loop": true}

A job's directory name is ``<prompt slug>-s<seed>-<hash>``, the hash over everything that
defines the job (preset, prompt, seed, frames, mesh path, overrides in order), so the same
command always maps a job to the same directory and two different jobs never share one.

Example::

    lines = read_prompts("prompts.txt")            # or read_prompts(prompt_set_path("paper-user-study"))
    jobs = make_jobs(lines, preset="cpu-tiny", seeds=(0, 1), overrides=("dynamic.steps=20",))
    jobs[0].name        # 'a-corgi-wagging-its-tail-s0-1f3a9c0e'
    jobs[0].config()    # the job's resolved PipelineConfig
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from textmesh4d.errors import ConfigError

PROMPT_SETS: dict[str, str] = {
    "paper-user-study": "paper-user-study.txt",
}
"""Prompt sets shipped in the package (name → file in ``textmesh4d/batch/prompt_sets``).
``paper-user-study``: the 48 user-study prompts printed in the appendix of the TextMesh4D
paper."""

JSON_LINES_SUFFIXES = (".jsonl", ".ndjson")
"""File name endings read as JSON Lines; any other prompt file is read as text."""

_JSON_KEYS = ("prompt", "seed", "frames", "mesh", "set", "window", "loop", "seconds", "clips")

RunState = Literal["done", "started", "new"]
"""What a run directory holds: a finished run, a run that has started (it has its
``config.json``; it resumes from its checkpoint), or nothing of a run yet."""


@dataclass(frozen=True)
class PromptLine:
    """One job-defining line of a prompt file."""

    prompt: str
    """The text prompt."""
    line: int
    """Line number in the file (1-based), for messages."""
    seed: int | None = None
    """The line's own seed (None: each of the command's seeds)."""
    frames: int | None = None
    """Number of frames (None: the preset's)."""
    mesh: str | None = None
    """A mesh to animate (an ``animate`` job), as an absolute path."""
    overrides: tuple[str, ...] = ()
    """The line's own ``key=value`` overrides."""
    clips: tuple[tuple[str, str], ...] = ()
    """Named clips (name, motion prompt), in order: one dynamic stage each (``"clips"``)."""


@dataclass(frozen=True)
class Job:
    """One run of the pipeline: a prompt, a seed and the settings it runs with."""

    prompt: str
    """The text prompt."""
    seed: int
    """Seed of every random draw of the run."""
    preset: str = "paper"
    """Pipeline preset (a name of ``pipeline.PIPELINE_PRESETS``)."""
    frames: int | None = None
    """Number of frames (None: the preset's)."""
    mesh: str | None = None
    """Mesh to animate (absolute path); None for a ``generate`` job."""
    overrides: tuple[str, ...] = ()
    """Overrides in the order they apply: the command's ``--set``, then the line's ``set``."""
    line: int = 0
    """Line of the prompt file the job comes from (0: not from a file)."""
    clips: tuple[tuple[str, str], ...] = ()
    """Named clips (name, motion prompt), in order (none: one clip, the prompt's)."""

    @property
    def kind(self) -> str:
        """``animate`` when the job has a mesh, else ``generate``."""
        return "animate" if self.mesh else "generate"

    def key(self) -> dict[str, Any]:
        """Everything that defines the job (what its directory name hashes)."""
        return {
            "preset": self.preset,
            "prompt": self.prompt,
            "seed": self.seed,
            "frames": self.frames,
            "mesh": self.mesh,
            "set": list(self.overrides),
        } | ({"clips": [list(c) for c in self.clips]} if self.clips else {})

    @property
    def name(self) -> str:
        """The job's directory name: ``<prompt slug>-s<seed>-<8 hex digits of its key>``."""
        digest = hashlib.sha256(json.dumps(self.key(), sort_keys=True).encode()).hexdigest()
        return f"{slug(self.prompt)}-s{self.seed}-{digest[:8]}"

    def config(self):
        """The job's resolved :class:`~textmesh4d.pipeline.PipelineConfig` (ConfigError if invalid)."""
        from textmesh4d.pipeline import resolve_config

        try:
            cfg = resolve_config(
                self.preset,
                prompt=self.prompt,
                seed=self.seed,
                frames=self.frames,
                from_mesh=self.mesh,
                overrides=list(self.overrides),
            )
            if self.clips:
                from textmesh4d.pipeline.clips import clips_from_mapping

                cfg.clips = clips_from_mapping(dict(self.clips))
            return cfg
        except ConfigError as exc:
            where = f"line {self.line}: " if self.line else ""
            raise ConfigError(f"{where}{exc}") from None


def slug(text: str, length: int = 40) -> str:
    """Lower-case letters and digits of ``text`` joined by ``-``, at most ``length`` characters."""
    out = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:length].rstrip("-")
    return out or "job"


def prompt_set_path(name: str) -> Path:
    """The file of the shipped prompt set ``name`` (ConfigError naming the known ones)."""
    if name not in PROMPT_SETS:
        raise ConfigError(f"unknown prompt set {name!r} (known: {', '.join(PROMPT_SETS)})")
    return Path(str(resources.files("textmesh4d.batch") / "prompt_sets" / PROMPT_SETS[name]))


def read_prompts(path: str | Path) -> list[PromptLine]:
    """The job-defining lines of a text or JSON Lines prompt file (ConfigError on a bad line)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read prompt file {path}: {exc}") from None
    json_lines = path.name.lower().endswith(JSON_LINES_SUFFIXES)
    out = []
    for number, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if json_lines:
            out.append(_json_line(stripped, number, path))
        else:
            out.append(PromptLine(prompt=stripped, line=number))
    if not out:
        raise ConfigError(f"prompt file {path} holds no prompt")
    return out


def _json_line(text: str, number: int, path: Path) -> PromptLine:
    where = f"{path}:{number}"
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{where}: not JSON ({exc.msg})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected an object with a prompt")
    unknown = sorted(set(data) - set(_JSON_KEYS))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(_JSON_KEYS)})")
    clips = _json_clips(data.get("clips"), where)
    prompt = data.get("prompt", clips[0][1] if clips else None)  # animate: the first clip's
    if not isinstance(prompt, str) or not prompt.strip():
        raise ConfigError(f"{where}: 'prompt' must be a non-empty string")
    for key in ("seed", "frames"):
        value = data.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
            raise ConfigError(f"{where}: {key!r} must be an integer")
    mesh = data.get("mesh")
    if mesh is not None:
        if not isinstance(mesh, str) or not mesh:
            raise ConfigError(f"{where}: 'mesh' must be a path")
        mesh = str((path.parent / Path(mesh).expanduser()).resolve())
    sets = data.get("set", [])
    if isinstance(sets, str):
        sets = [sets]
    if not isinstance(sets, list) or not all(isinstance(s, str) for s in sets):
        raise ConfigError(f"{where}: 'set' must be a list of key=value strings")
    sets = _clip_sets(data, where) + sets
    return PromptLine(
        prompt=prompt.strip(),
        line=number,
        seed=data.get("seed"),
        frames=data.get("frames"),
        mesh=mesh,
        overrides=tuple(sets),
        clips=clips,
    )


def _clip_sets(data: dict, where: str) -> list[str]:
    """The line's ``window``, ``loop`` and ``seconds`` as ``dynamic.*`` / ``export.fps`` overrides."""
    from textmesh4d.dynamic.options import clip_overrides

    window, loop, seconds = data.get("window"), data.get("loop", False), data.get("seconds")
    if window is not None and (isinstance(window, bool) or not isinstance(window, int)):
        raise ConfigError(f"{where}: 'window' must be an integer")
    if not isinstance(loop, bool):
        raise ConfigError(f"{where}: 'loop' must be true or false")
    if seconds is not None and (isinstance(seconds, bool) or not isinstance(seconds, (int, float))):
        raise ConfigError(f"{where}: 'seconds' must be a number")
    try:
        return clip_overrides(
            "dynamic", "export", window=window, loop=loop, seconds=seconds,
            frames_given=data.get("frames") is not None,
        )  # fmt: skip
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _json_clips(value: object, where: str) -> tuple[tuple[str, str], ...]:
    """A line's ``"clips": {"walk": "prompt", …}`` as (name, prompt) pairs, checked."""
    if value is None:
        return ()
    from textmesh4d.pipeline.clips import clips_from_mapping

    if isinstance(value, dict) and not all(isinstance(v, str) for v in value.values()):
        raise ConfigError(f'{where}: "clips" maps each clip name to its prompt')
    try:
        return tuple((c.name, c.prompt) for c in clips_from_mapping(value, "clips"))
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def make_jobs(
    lines: list[PromptLine],
    *,
    preset: str = "paper",
    seeds: tuple[int, ...] = (0,),
    overrides: tuple[str, ...] = (),
) -> list[Job]:
    """Each line × each seed (a line with its own seed: that one), in file order.

    Two lines that make the same job are a ConfigError (they would share a directory).
    """
    if not seeds:
        raise ConfigError("--seeds: give at least one seed")
    jobs: list[Job] = []
    seen: dict[str, int] = {}
    for pl in lines:
        for seed in (pl.seed,) if pl.seed is not None else seeds:
            job = Job(
                prompt=pl.prompt,
                seed=int(seed),
                preset=preset,
                frames=pl.frames,
                mesh=pl.mesh,
                overrides=(*overrides, *pl.overrides),
                line=pl.line,
                clips=pl.clips,
            )
            if job.name in seen:
                raise ConfigError(
                    f"line {pl.line} repeats the job of line {seen[job.name]} "
                    f"({job.prompt!r}, seed {seed})"
                )
            seen[job.name] = pl.line
            jobs.append(job)
    return jobs


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"0,1,2"`` → ``(0, 1, 2)`` (ConfigError on anything but integers)."""
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise ConfigError(f"--seeds {text!r}: give integers separated by commas") from None
    if not seeds:
        raise ConfigError("--seeds: give at least one seed")
    return seeds


def says_finished(metrics: str | Path) -> bool:
    """Whether the metrics file ``metrics`` says its run finished (False when it is missing or
    unreadable: written atomically, so unreadable means foreign, and resume decides)."""
    try:
        return json.loads(Path(metrics).read_text(encoding="utf-8")).get("finished") is True
    except (OSError, ValueError, AttributeError):
        return False


def run_state(run_dir: str | Path) -> RunState:
    """What ``run_dir`` holds: ``done`` (its metrics say finished), ``started``, or ``new``."""
    run_dir = Path(run_dir)
    if says_finished(run_dir / "metrics.json"):
        return "done"
    return "started" if (run_dir / "config.json").is_file() else "new"
