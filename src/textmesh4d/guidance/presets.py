"""Prior presets: which models, scales, schedules and resolutions a run uses.

- ``paper``: the models and settings of the method (GPU): MVDream (scale 50, x0
  reconstruction) plus Stable Diffusion 2.1 base SDS (scale 100) for the static stage,
  ZeroScope v2 576w video SDS (scale 100, 320×576) for the dynamic stage.
- ``cpu-tiny``: tiny random-weight priors of the same architectures built from config,
  tiny resolutions: the whole plumbing on a laptop in seconds. Its outputs are not
  meaningful and every description of it says so (``random_weights: true``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from textmesh4d.config import to_dict
from textmesh4d.errors import ConfigError
from textmesh4d.guidance.mvdream import MVDreamCameraConfig, MVDreamConfig
from textmesh4d.guidance.score_distillation import Precision, WeightSource
from textmesh4d.guidance.sds import SDSConfig
from textmesh4d.guidance.video import VideoSDSConfig
from textmesh4d.guidance.vsd import VSDConfig


@dataclass
class PriorsPreset:
    """The priors of one run: the static stage's 3D and 2D terms and the dynamic stage's video term."""

    name: str = "paper"
    """Preset name."""
    mvdream: MVDreamConfig = field(default_factory=MVDreamConfig)
    """Static stage, 3D-aware term (SDS-3D)."""
    static_2d: Literal["sds", "vsd"] = "sds"
    """Which 2D term the static stage uses: Stable Diffusion SDS or VSD."""
    sds: SDSConfig = field(default_factory=SDSConfig)
    """Static stage, 2D term when ``static_2d`` is "sds"."""
    vsd: VSDConfig = field(default_factory=VSDConfig)
    """Static stage, 2D term when ``static_2d`` is "vsd"."""
    video: VideoSDSConfig = field(default_factory=VideoSDSConfig)
    """Dynamic stage, video score distillation."""

    @property
    def static_2d_config(self) -> SDSConfig | VSDConfig:
        return self.sds if self.static_2d == "sds" else self.vsd

    @property
    def uses_random_weights(self) -> bool:
        """True when any prior of the preset has random weights."""
        configs = (self.mvdream, self.static_2d_config, self.video)
        return any(c.weights is WeightSource.TINY_RANDOM for c in configs)

    def describe(self) -> dict:
        """JSON-ready summary for a run's log and metrics.json."""
        info = {
            "preset": self.name,
            "random_weights": self.uses_random_weights,
            "static_3d": {
                "model": self.mvdream.checkpoint or self.mvdream.model,
                "guidance_scale": self.mvdream.distill.guidance_scale,
            },
            "static_2d": {
                "prior": self.static_2d,
                "model": self.static_2d_config.model,
                "guidance_scale": self.static_2d_config.distill.guidance_scale,
            },
            "video": {
                "model": self.video.model,
                "guidance_scale": self.video.distill.guidance_scale,
                "resolution": [self.video.height, self.video.width],
            },
        }
        if self.uses_random_weights:
            info["note"] = (
                "priors have tiny random weights: results show the plumbing only, not the method's quality"
            )
        return info

    def to_dict(self) -> dict:
        return to_dict(self)


def paper_preset() -> PriorsPreset:
    """The method's models and settings (needs a GPU and the published weights)."""
    return PriorsPreset(name="paper")


def cpu_tiny_preset() -> PriorsPreset:
    """Tiny random-weight priors of the same architectures, tiny resolutions, fp32."""
    tiny = {"weights": WeightSource.TINY_RANDOM, "precision": Precision.FP32}
    return PriorsPreset(
        name="cpu-tiny",
        mvdream=MVDreamConfig(
            **tiny, resolution=16, cameras=MVDreamCameraConfig(render_resolution=32)
        ),
        sds=SDSConfig(**tiny, resolution=16),
        vsd=VSDConfig(**tiny, resolution=16),
        video=VideoSDSConfig(**tiny, height=16, width=32),
    )


PRESETS: dict[str, Callable[[], PriorsPreset]] = {
    "paper": paper_preset,
    "cpu-tiny": cpu_tiny_preset,
}
"""Preset name → constructor."""


def get_preset(name: str) -> PriorsPreset:
    """The preset called ``name``; ConfigError naming the known ones otherwise."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r} (known: {', '.join(PRESETS)})")
    return PRESETS[name]()


def preset_models(preset: PriorsPreset) -> list[tuple[str, str | None]]:
    """(hub id or path, file or None) of every model ``preset``'s priors load, without repeats."""
    from textmesh4d.guidance.registry import required_models

    seen: list[tuple[str, str | None]] = []
    for config in (preset.mvdream, preset.static_2d_config, preset.video):
        for item in required_models(config):
            if item not in seen:
                seen.append(item)
    return seen
