"""Build a prior from its config: the one entry point stages and commands use.

    guidance = build_guidance(VideoSDSConfig(), "a dog wagging its tail", device="cuda")
    out = guidance(GuidanceInput(frames, cameras, step, max_steps))
    out.loss.backward()

:func:`required_models` lists what a config needs and :func:`check_models` raises the
:class:`~textmesh4d.errors.ModelNotAvailableError` for the first missing one, so a run
can fail before its first optimization step; :func:`build_guidance` checks the same.
"""

from __future__ import annotations

import torch

from textmesh4d.errors import ConfigError
from textmesh4d.guidance.base import Guidance
from textmesh4d.guidance.models import ensure_available, load_diffusion_components
from textmesh4d.guidance.mvdream import MVDreamConfig, MVDreamSDS, load_mvdream_components
from textmesh4d.guidance.prompts import check_prompt
from textmesh4d.guidance.random_weights import random_components
from textmesh4d.guidance.score_distillation import (
    DiffusionComponents,
    WeightSource,
    place,
    resolve_dtype,
)
from textmesh4d.guidance.sds import SDSConfig, StableDiffusionSDS
from textmesh4d.guidance.tiny import TinyKind, tiny_components
from textmesh4d.guidance.video import VideoSDS, VideoSDSConfig
from textmesh4d.guidance.vsd import VSD, VSDConfig

PriorConfig = SDSConfig | MVDreamConfig | VSDConfig | VideoSDSConfig
"""The config types :func:`build_guidance` accepts."""

_TINY_KIND = {
    SDSConfig: TinyKind.SD,
    VSDConfig: TinyKind.SD,
    MVDreamConfig: TinyKind.MVDREAM,
    VideoSDSConfig: TinyKind.VIDEO,
}


def required_models(config: PriorConfig) -> list[tuple[str, str | None]]:
    """(hub id or path, file name or None for a folder) of every model ``config`` loads."""
    if config.weights.is_random:
        return []  # built from config: nothing to download
    models: list[tuple[str, str | None]] = [(config.model, None)]
    if isinstance(config, MVDreamConfig) and config.checkpoint is not None:
        models.append((config.checkpoint, config.checkpoint_file))
    if isinstance(config, VSDConfig) and config.lora_model not in (None, config.model):
        models.append((config.lora_model, None))
    return models


def check_models(*configs: PriorConfig) -> None:
    """Raise ModelNotAvailableError (naming the model and the download command) if any is missing."""
    for config in configs:
        ensure_available(required_models(config))


def _components(config: PriorConfig, model: str, device: torch.device) -> DiffusionComponents:
    if config.weights is WeightSource.TINY_RANDOM:
        seed = config.seed if config.seed is not None else 0
        parts = tiny_components(_TINY_KIND[type(config)], seed)
        dtype = resolve_dtype(config.precision, device)
        place(parts.unet, device, dtype)
        place(parts.vae, device, dtype)
        place(parts.text_encoder, device)
        return parts
    if config.weights is WeightSource.RANDOM:
        seed = config.seed if config.seed is not None else 0
        return random_components(
            _TINY_KIND[type(config)],
            seed,
            model=model,
            dtype=resolve_dtype(config.precision, device),
            device=device,
        )
    dtype = resolve_dtype(config.precision, device)
    if isinstance(config, MVDreamConfig):
        return load_mvdream_components(config, dtype, device)
    return load_diffusion_components(model, dtype=dtype, device=device)


def build_guidance(
    config: PriorConfig, prompt: str, *, device: torch.device | str | None = None
) -> Guidance:
    """The guidance ``config`` describes, conditioned on ``prompt``, its models on ``device``.

    ``device`` defaults to the CPU; the guidance moves itself to the frames' device on a call
    if they differ. Raises ModelNotAvailableError (missing weights) or ConfigError (empty
    prompt, unknown config) before anything is optimized.
    """
    check_prompt(prompt)
    device, parts = _loaded(config, device)
    if isinstance(config, VSDConfig):
        lora = None
        if (
            config.lora_model not in (None, config.model)
            and config.weights is WeightSource.PRETRAINED
        ):
            lora = load_diffusion_components(
                config.lora_model, dtype=resolve_dtype(config.precision, device), device=device
            )
        guidance = VSD(parts, prompt, config, lora)
    else:
        guidance = _guidance_class(config)(parts, prompt, config)
    guidance = guidance.to(device)
    _compile_unet(config, [guidance], device)
    return guidance


_SHARED_KINDS = (
    (SDSConfig, StableDiffusionSDS),
    (MVDreamConfig, MVDreamSDS),
    (VideoSDSConfig, VideoSDS),
)
"""The configs whose guidances may share one set of weights, and the guidance each builds
(VSD trains a LoRA per guidance)."""


def _guidance_class(config: PriorConfig) -> type[Guidance]:
    return next(guidance for kind, guidance in _SHARED_KINDS if isinstance(config, kind))


def _loaded(
    config: PriorConfig, device: torch.device | str | None
) -> tuple[torch.device, DiffusionComponents]:
    """The device and ``config``'s model components on it (ConfigError for an unknown config,
    ModelNotAvailableError for missing weights)."""
    device = torch.device(device or "cpu")
    if not isinstance(config, (VSDConfig, *(kind for kind, _ in _SHARED_KINDS))):
        raise ConfigError(f"no guidance is built from {type(config).__name__}")
    check_models(config)
    return device, _components(config, config.model, device)


def _compile_unet(config: PriorConfig, guidances: list[Guidance], device: torch.device) -> None:
    """``loading.compile`` on CUDA: one compiled UNet for the guidances that share it, made
    after their constructors set its attention processors."""
    if not (config.loading.compile and device.type == "cuda"):
        return
    compiled = torch.compile(guidances[0].components.unet)
    for guidance in guidances:
        guidance.components.unet = compiled


def build_guidances(
    config: PriorConfig, prompts: list[str], *, device: torch.device | str | None = None
) -> list[Guidance]:
    """One guidance per prompt, as :func:`build_guidance` builds it, with the weights loaded
    once: the guidances share the UNet and VAE, each keeps its own prompt embeddings and
    random generator (the clips of one run). VSD, whose LoRA is trained per guidance, is
    built once per prompt."""
    import copy

    for prompt in prompts:
        check_prompt(prompt)
    if len(prompts) == 1 or isinstance(config, VSDConfig):
        return [build_guidance(config, prompt, device=device) for prompt in prompts]
    device, parts = _loaded(config, device)
    cls = _guidance_class(config)
    # a shallow copy each: a guidance drops its copy's text encoder once its prompt is encoded
    guidances = [cls(copy.copy(parts), prompt, config).to(device) for prompt in prompts]
    _compile_unet(config, guidances, device)
    return guidances
