"""Prior presets: which models, scales, schedules and resolutions a run uses.

- ``paper``: the models and settings of the method (GPU): MVDream (scale 50, x0
  reconstruction) plus Stable Diffusion 2.1 base SDS (scale 100) for the static stage,
  ZeroScope v2 576w video SDS (scale 100, 320×576) for the dynamic stage.
- ``paper-rehearsal``: ``paper`` exactly with full-size random weights built from the
  shipped config files (``weights=random``): paper scale without downloading a byte;
  outputs are meaningless and described so (``random_weights: true``).
- ``paper-lowvram``: ``paper`` with the memory levers on (fp16 on CUDA, SDPA, the VAE
  one image per call with activation checkpointing, 4 video frames through the VAE with
  gradient).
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
from textmesh4d.guidance.score_distillation import AttentionBackend, Precision, WeightSource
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
        return any(c.weights.is_random for c in configs)

    @property
    def weight_sources(self) -> list[str]:
        """The weight sources of the priors the preset uses (3D, 2D, video), without repeats."""
        sources = [c.weights.value for c in (self.mvdream, self.static_2d_config, self.video)]
        return list(dict.fromkeys(sources))

    def describe(self) -> dict:
        """JSON-ready summary for a run's log and metrics.json."""
        info = {
            "preset": self.name,
            "random_weights": self.uses_random_weights,
            "weights": self.weight_sources,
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
            kind = "full-size random" if "random" in self.weight_sources else "tiny random"
            info["note"] = (
                f"priors have {kind} weights: results show the plumbing only, not the method's quality"
            )
        return info

    def to_dict(self) -> dict:
        return to_dict(self)


def paper_preset() -> PriorsPreset:
    """The method's models and settings (needs a GPU and the published weights).

    Every prior encodes its renders one image per VAE call with activation checkpointing
    where the device's free memory cannot hold the activations (``checkpoint_auto``; the
    same values and gradients as one batched call, one extra encoder forward): with
    gradient through the encoder, one 512² image keeps about 3 GiB of fp32 activations
    and one 320×576 video frame about 2 GiB, so the 4 SD views or 2 × 12 video frames of a
    step would otherwise need 12 or 50 GiB.
    """
    preset = PriorsPreset(name="paper")
    for prior in (preset.mvdream, preset.sds, preset.vsd, preset.video):
        prior.vae.chunk_size = 1
        prior.vae.checkpoint = True
        prior.vae.checkpoint_auto = True  # keep the activations where the memory holds them
    return preset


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


def paper_rehearsal_preset() -> PriorsPreset:
    """``paper`` exactly (architectures, resolutions, scales), with full-size random weights."""
    preset = paper_preset()
    preset.name = "paper-rehearsal"
    for prior in (preset.mvdream, preset.sds, preset.vsd, preset.video):
        prior.loading.weights = WeightSource.RANDOM
    return preset


def paper_lowvram_preset() -> PriorsPreset:
    """``paper`` with the memory levers on: fp16 weights where the device has them (AUTO:
    fp16 on CUDA), SDPA attention, VAE encoding one image per call with activation
    checkpointing, and only 4 video frames differentiated through the VAE (4D-fy's
    ``low_ram_vae``)."""
    preset = paper_preset()  # already one image per VAE call, checkpointed
    preset.name = "paper-lowvram"
    for prior in (preset.mvdream, preset.sds, preset.vsd, preset.video):
        prior.loading.precision = Precision.AUTO
        prior.loading.attention = AttentionBackend.SDPA
    preset.video.vae.frames_with_grad = LOWVRAM_FRAMES_WITH_GRAD
    return preset


LOWVRAM_FRAMES_WITH_GRAD = 4
"""Video frames differentiated through the VAE encoder in paper-lowvram (4D-fy's low-VRAM value)."""

PRESETS: dict[str, Callable[[], PriorsPreset]] = {
    "paper": paper_preset,
    "paper-rehearsal": paper_rehearsal_preset,
    "paper-lowvram": paper_lowvram_preset,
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
