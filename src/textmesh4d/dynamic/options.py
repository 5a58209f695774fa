"""The clip options of the commands (``--window``, ``--loop``, ``--seconds``, ``--fps``) as overrides.

The options set the dynamic stage's fields whatever the config calls the stage
(``dynamic`` in the pipeline, ``stage`` in ``demo`` and ``fit``) and the playback rate of
the exports; :func:`clip_overrides` turns them into ``key=value`` overrides, checked before
any work. ``--seconds S`` gives L = round(S·fps) frames (``--fps``, default 24) and plays
them at that rate; it does not go with ``--frames``.
"""

from __future__ import annotations

from textmesh4d.errors import ConfigError

DEFAULT_FPS = 24.0
"""Frames per second of ``--seconds`` when ``--fps`` is not given."""


def frames_for_seconds(seconds: float, fps: float = DEFAULT_FPS) -> int:
    """L = round(seconds·fps); ConfigError unless that is at least one frame."""
    if not fps > 0:
        raise ConfigError(f"--fps must be positive, got {fps:g}")
    if not seconds > 0:
        raise ConfigError(f"--seconds must be positive, got {seconds:g}")
    frames = round(seconds * fps)
    if frames < 1:
        raise ConfigError(f"--seconds {seconds:g} at {fps:g} fps is less than one frame")
    return frames


def clip_overrides(
    stage: str,
    export: str,
    *,
    window: int | None = None,
    loop: bool = False,
    seconds: float | None = None,
    fps: float | None = None,
    frames_given: bool = False,
    resume: bool = False,
) -> list[str]:
    """Overrides ``<stage>.window/loop/num_frames`` and ``<export>.fps`` from the options.

    ``frames_given``: ``--frames`` was given too (an error with ``--seconds``);
    ``resume``: the command continues a run (an error with any of these options).
    """
    given = {"--window": window, "--loop": loop or None, "--seconds": seconds, "--fps": fps}
    if resume:
        named = [name for name, value in given.items() if value is not None]
        if named:
            raise ConfigError(
                f"--resume continues a run with its own config; do not also give {named[0]}"
            )
        return []
    items: list[str] = []
    if window is not None:
        if window < 0:
            raise ConfigError(f"--window must be 0 (all frames) or more, got {window}")
        items.append(f"{stage}.window={window}")
    if loop:
        items.append(f"{stage}.loop=true")
    if seconds is not None:
        if frames_given:
            raise ConfigError("give --frames or --seconds, not both")
        frames = frames_for_seconds(seconds, DEFAULT_FPS if fps is None else fps)
        items.append(f"{stage}.num_frames={frames}")
    if fps is not None or seconds is not None:
        rate = DEFAULT_FPS if fps is None else fps
        if not rate > 0:
            raise ConfigError(f"--fps must be positive, got {rate:g}")
        items.append(f"{export}.fps={rate}")
    return items
