"""Several named clips of one character in one run: :class:`ClipConfig` and its checks.

``generate OBJECT_PROMPT --clip walk="…" --clip jump="…"`` (or ``animate MESH --clip …``)
runs the static stage once (or loads the mesh), then one dynamic stage per clip on the same
canonical mesh, each with its own motion prompt and, optionally, its own frame count,
length in seconds or loop; the exports hold every clip (:mod:`textmesh4d.export.clips`).
With no clips a run is the one-clip case it always was.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from textmesh4d.config import param, validate
from textmesh4d.dynamic.options import DEFAULT_FPS, frames_for_seconds
from textmesh4d.errors import ConfigError, ExportError
from textmesh4d.export.clips import check_clip_names


@dataclass
class ClipConfig:
    """One named clip of a run: its motion prompt and what it changes of the dynamic stage."""

    name: str = ""
    """The clip's name: it names the glTF animation, the USD file (``animation_<name>.usd``)
    and the checkpoint (letters, digits and _, not starting with a digit)."""
    prompt: str = ""
    """The motion prompt of this clip's dynamic stage."""
    num_frames: int | None = param(None, ge=1)
    """Frames L of this clip (None: ``dynamic.num_frames``, or ``seconds``)."""
    seconds: float | None = param(None, gt=0)
    """Length of this clip in seconds: L = round(seconds · export.fps) (instead of
    ``num_frames``)."""
    loop: bool | None = None
    """Whether this clip is a cycle (None: ``dynamic.loop``)."""

    def check(self) -> None:
        if self.num_frames is not None and self.seconds is not None:
            raise ConfigError(f"clip {self.name!r}: give its frames or its seconds, not both")


def check_clips(clips: list[ClipConfig], dynamic=None, fps: float | None = None) -> None:
    """ConfigError (one line) for a bad clip list: a name used twice or not valid, an empty
    prompt, out-of-range frames or seconds; with the run's ``dynamic`` config and ``fps``,
    also each clip's own dynamic config (:func:`clip_dynamic_config`)."""
    for clip in clips:
        if not isinstance(clip, ClipConfig):
            raise ConfigError(f"clips must be ClipConfig entries, got {type(clip).__name__}")
        validate(clip, f"clips.{clip.name or '?'}.")
        if not clip.prompt.strip():
            raise ConfigError(f"clip {clip.name!r} has an empty prompt")
    try:
        check_clip_names([clip.name for clip in clips])
    except ExportError as exc:
        raise ConfigError(str(exc)) from None
    if dynamic is not None:
        for clip in clips:
            clip_dynamic_config(dynamic, clip, fps or DEFAULT_FPS)


def clip_dynamic_config(dynamic, clip: ClipConfig, fps: float):
    """The :class:`~textmesh4d.dynamic.stage.DynamicStageConfig` of one clip: ``dynamic`` with
    the clip's frames (or ``round(seconds · fps)``) and loop, where the clip sets them."""
    changes: dict = {}
    if clip.num_frames is not None:
        changes["num_frames"] = clip.num_frames
    elif clip.seconds is not None:
        try:
            changes["num_frames"] = frames_for_seconds(clip.seconds, fps)
        except ConfigError as exc:
            raise ConfigError(f"clip {clip.name!r}: {exc}") from None
    if clip.loop is not None:
        changes["loop"] = clip.loop
    out = dataclasses.replace(dynamic, **changes)
    validate(out, "dynamic.")
    return out


def _pairs(option: str, values: list[str] | None) -> list[tuple[str, str]]:
    """``NAME=VALUE`` items of a repeatable option as (name, value); ConfigError otherwise."""
    out = []
    for item in values or []:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ConfigError(f"{option} takes NAME=VALUE, got {item!r}")
        out.append((name.strip(), value))
    return out


def clips_from_options(
    clip: list[str] | None = None,
    frames: list[str] | None = None,
    seconds: list[str] | None = None,
    loop: list[str] | None = None,
) -> list[ClipConfig]:
    """The clips of ``--clip NAME=PROMPT`` (repeatable, in order), ``--clip-frames NAME=N``,
    ``--clip-seconds NAME=S`` and ``--clip-loop NAME``; checked (:func:`check_clips`)."""
    clips = [ClipConfig(name=n, prompt=p.strip()) for n, p in _pairs("--clip", clip)]
    by_name = {c.name: c for c in clips}
    if len(by_name) != len(clips):
        check_clips(clips)  # names the repeated one

    def find(option: str, name: str) -> ClipConfig:
        if name not in by_name:
            known = ", ".join(by_name) or "none"
            raise ConfigError(f"{option} {name}: no --clip of that name (the clips: {known})")
        return by_name[name]

    for name, value in _pairs("--clip-frames", frames):
        try:
            find("--clip-frames", name).num_frames = int(value)
        except ValueError:
            raise ConfigError(f"--clip-frames {name}={value}: not a whole number") from None
    for name, value in _pairs("--clip-seconds", seconds):
        try:
            find("--clip-seconds", name).seconds = float(value)
        except ValueError:
            raise ConfigError(f"--clip-seconds {name}={value}: not a number") from None
    for name in loop or []:
        find("--clip-loop", name).loop = True
    check_clips(clips)
    return clips


def clips_from_mapping(mapping: object, where: str = "clips") -> list[ClipConfig]:
    """The clips of a ``{"walk": "prompt", …}`` mapping (batch lines, the app), in order;
    a value may also be ``{"prompt": …, "frames": N, "seconds": S, "loop": true}``."""
    if not isinstance(mapping, dict) or not mapping:
        raise ConfigError(f'{where}: expected a mapping {{"name": "prompt", ...}}')
    clips = []
    for name, value in mapping.items():
        if isinstance(value, str):
            clips.append(ClipConfig(name=str(name), prompt=value.strip()))
            continue
        if not isinstance(value, dict) or not isinstance(value.get("prompt"), str):
            raise ConfigError(f'{where}.{name}: expected a prompt or {{"prompt": ...}}')
        unknown = sorted(set(value) - {"prompt", "frames", "seconds", "loop"})
        if unknown:
            raise ConfigError(f"{where}.{name}: unknown key {unknown[0]!r}")
        clips.append(
            ClipConfig(
                name=str(name),
                prompt=value["prompt"].strip(),
                num_frames=value.get("frames"),
                seconds=value.get("seconds"),
                loop=value.get("loop"),
            )
        )
    check_clips(clips)
    return clips
