"""The pipeline's configs and presets: what a run does, and how a new run's config is resolved.

:class:`PipelineConfig` holds the priors, both stages, exports, checkpoints and evaluation;
``PIPELINE_PRESETS`` names the full configs a run starts from (``paper``, ``paper-rehearsal``,
``paper-lowvram``, ``cpu-tiny``); :func:`resolve_config` applies a run's options and
``--set`` overrides and validates the result before any work.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from textmesh4d.config import apply_overrides, param, validate
from textmesh4d.dynamic.stage import DynamicStageConfig
from textmesh4d.errors import ConfigError
from textmesh4d.export.convert import FORMATS, check_formats
from textmesh4d.export.preview import PreviewConfig
from textmesh4d.export.rig import RigConfig
from textmesh4d.guidance.clip_score import CLIPScoreConfig
from textmesh4d.guidance.presets import PriorsPreset, get_preset
from textmesh4d.pipeline.clips import ClipConfig, check_clips
from textmesh4d.static.stage import StaticStageConfig


@dataclass
class ExportConfig:
    """What the run writes at the end."""

    formats: tuple[str, ...] = FORMATS
    """Export formats (glb, usd, obj, mp4, gif, png; the rigs glb-skinned and usd-skel, and
    Blender's fbx and abc, only when listed)."""
    fps: float = param(24.0, gt=0)
    """Playback rate of the animation."""
    preview: PreviewConfig = field(default_factory=PreviewConfig)
    """Rendering of the video and contact-sheet exports."""
    rig: RigConfig = field(default_factory=RigConfig)
    """Skinning decomposition of the glb-skinned and usd-skel exports."""
    blender: str = ""
    """Blender for the fbx and abc exports: an executable or a Python that imports bpy
    ("": $TEXTMESH4D_BLENDER, else the sidecar of `textmesh4d blender install`)."""

    def check(self) -> None:
        check_formats(self.formats, self.blender)


@dataclass
class CheckpointConfig:
    """Checkpoints and previews while running."""

    every: int = param(50, ge=1)
    """Steps between checkpoints (a killed run loses at most this many)."""
    preview_every: int = param(200, ge=0)
    """Steps between preview images (0: none while running)."""
    preview_resolution: int = param(128, ge=16, le=2048)
    """Side of each preview view in pixels."""


@dataclass
class EvaluationConfig:
    """Measurements written to metrics.json."""

    clip_score: bool = True
    """Score renders against the prompt with CLIP when its weights are available."""
    clip: CLIPScoreConfig = field(default_factory=CLIPScoreConfig)
    """The CLIP model."""
    views: int = param(4, ge=1)
    """Views (evenly spaced in azimuth) rendered for the CLIP score."""
    resolution: int = param(224, ge=16, le=1024)
    """Side of those renders in pixels."""


@dataclass
class PipelineConfig:
    """A whole run: priors, both stages, exports, checkpoints, evaluation."""

    prompt: str = ""
    """The text prompt."""
    seed: int = 0
    """Seed of every random draw of the run (stages and priors)."""
    preset: str = "paper"
    """Name of the preset the run started from (paper, paper-rehearsal, paper-lowvram, cpu-tiny)."""
    device: str = "auto"
    """Torch device: ``auto`` (CUDA when available, else the CPU), ``cpu``, ``cuda``, ``cuda:1``..."""
    from_mesh: str | None = None
    """Start at the dynamic stage with this mesh file instead of the static stage."""
    priors: PriorsPreset = field(default_factory=PriorsPreset)
    """The priors: multi-view and 2-D terms of the static stage, video term of the dynamic stage."""
    static: StaticStageConfig = field(default_factory=StaticStageConfig)
    """The static stage."""
    dynamic: DynamicStageConfig = field(default_factory=DynamicStageConfig)
    """The dynamic stage."""
    clips: list[ClipConfig] = field(default_factory=list)
    """Named clips of one character (``--clip NAME=PROMPT``): one dynamic stage per clip on
    the same canonical mesh, each with its own prompt (empty: one clip, ``prompt``'s)."""
    export: ExportConfig = field(default_factory=ExportConfig)
    """Exports."""
    checkpoints: CheckpointConfig = field(default_factory=CheckpointConfig)
    """Checkpoints and previews."""
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    """Metrics."""

    threads: int = param(0, ge=0)
    """CPU threads of torch for the run, which the compiled CPU renderer also takes for its
    views (0: torch's default, read at the start); a fixed count is what makes CPU runs repeat
    bit for bit."""

    def check(self) -> None:
        if self.device != "auto" and not re.fullmatch(r"cpu|cuda(:\d+)?|mps", self.device):
            raise ConfigError(f"device={self.device!r} is not auto, cpu, cuda, cuda:N or mps")
        check_clips(self.clips, self.dynamic, self.export.fps)


def paper_config() -> PipelineConfig:
    """The method's settings (GPU, published weights)."""
    return PipelineConfig(preset="paper", priors=get_preset("paper"))


def cpu_tiny_config() -> PipelineConfig:
    """Tiny random priors and tiny stages: the whole plumbing on a CPU in well under a minute."""
    cfg = PipelineConfig(preset="cpu-tiny", priors=get_preset("cpu-tiny"), device="cpu")
    s = cfg.static
    s.neus.encoding.kind = "hashgrid"
    h = s.neus.encoding.hashgrid
    h.levels, h.log2_hashmap_size, h.base_resolution, h.per_level_scale = 4, 10, 8, 1.5
    s.neus.sdf.hidden, s.neus.color.hidden = 16, 16
    (
        s.neus.render.num_samples,
        s.neus.render.occupancy_resolution,
        s.neus.render.cos_anneal_end_steps,
    ) = 16, 16, 8
    s.optim.steps = 8
    s.views.resolution = 32
    s.marching_cubes.resolution, s.marching_cubes.target_faces = 32, 600
    s.refine.steps, s.refine.dof_samples = 4, 256
    s.texture.resolution, s.texture.padding = 64, 2
    d = cfg.dynamic
    d.num_frames, d.resolution, d.steps, d.views_per_step, d.dof_samples = 4, 32, 6, 1, 256
    cfg.export.preview = PreviewConfig(resolution=64, sheet_frames=2, sheet_views=2, batch=8)
    cfg.checkpoints.every, cfg.checkpoints.preview_every, cfg.checkpoints.preview_resolution = (
        2,
        4,
        32,
    )
    cfg.evaluation.resolution = 64
    return cfg


def paper_rehearsal_config() -> PipelineConfig:
    """``paper`` exactly with full-size random weights (nothing to download; outputs meaningless)."""
    return PipelineConfig(preset="paper-rehearsal", priors=get_preset("paper-rehearsal"))


def paper_lowvram_config() -> PipelineConfig:
    """``paper`` with the priors' memory levers on (guidance/presets.py: paper-lowvram)."""
    return PipelineConfig(preset="paper-lowvram", priors=get_preset("paper-lowvram"))


PIPELINE_PRESETS: dict[str, Callable[[], PipelineConfig]] = {
    "paper": paper_config,
    "paper-rehearsal": paper_rehearsal_config,
    "paper-lowvram": paper_lowvram_config,
    "cpu-tiny": cpu_tiny_config,
}
"""Preset name → full pipeline config."""


def resolve_config(
    preset: str = "paper",
    *,
    prompt: str | None = None,
    seed: int | None = None,
    frames: int | None = None,
    from_mesh: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
) -> PipelineConfig:
    """The config of a new run: ``preset``, then seed/frames/mesh options, then ``key.sub=value`` overrides.

    The seed is copied into every prior and the dynamic stage, so one number fixes the
    run. Unknown keys and out-of-range values raise ConfigError here, before any work.
    """
    if preset not in PIPELINE_PRESETS:
        raise ConfigError(f"unknown preset {preset!r} (known: {', '.join(PIPELINE_PRESETS)})")
    cfg = PIPELINE_PRESETS[preset]()
    if prompt is not None:
        cfg.prompt = prompt
    if seed is not None:
        cfg.seed = seed
    for prior in (cfg.priors.mvdream, cfg.priors.sds, cfg.priors.vsd, cfg.priors.video):
        prior.seed = cfg.seed
    cfg.dynamic.seed = cfg.seed
    if frames is not None:
        cfg.dynamic.num_frames = frames
    if from_mesh is not None:
        cfg.from_mesh = str(from_mesh)
    cfg = apply_overrides(cfg, list(overrides))
    if not cfg.prompt.strip():
        raise ConfigError("the prompt is empty")
    validate(cfg)
    return cfg
