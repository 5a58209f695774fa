"""Video score distillation (VDS) from a text-to-video UNet3D: ZeroScope v2 576w, ModelScope.

B rendered videos (B, L, H, W, 3) are resized frame by frame to the model's resolution
(320×576 for both models), encoded by the VAE one chunk of frames at a time (the lower
memory path), stacked into latents (B, 4, L, H/8, W/8), and scored as 4D-fy's video SDS:
one t per video in [0.02, 0.98]·T, ε̂ = ε_text + 100·(ε_text − ε_uncond)
(:attr:`CFGConvention.FROM_TEXT`), w = 1 − ᾱ_t broadcast per video (correct for B > 1).

Default model: ``cerspense/zeroscope_v2_576w``; ``ali-vilab/text-to-video-ms-1.7b``
(ModelScope) has the same architecture and is used by setting ``model``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from textmesh4d.config import param
from textmesh4d.errors import ConfigError
from textmesh4d.guidance.base import GuidanceInput, GuidanceOutput
from textmesh4d.guidance.loading import ModelLoadingConfig, flat_loading_keys
from textmesh4d.guidance.prompts import PromptConfig, PromptEmbeddings
from textmesh4d.guidance.score_distillation import (
    DiffusionComponents,
    DistillationConfig,
    LatentScoreDistillation,
    VaeEncodeConfig,
    resize_images,
    sds_gradient,
    set_attention_backend,
    step_logs,
    surrogate_loss,
)
from textmesh4d.guidance.sds import check_frames

ZEROSCOPE_MODEL = "cerspense/zeroscope_v2_576w"
MODELSCOPE_MODEL = "ali-vilab/text-to-video-ms-1.7b"


@flat_loading_keys
@dataclass
class VideoSDSConfig:
    """Video SDS from a text-to-video UNet3D."""

    model: str = ZEROSCOPE_MODEL
    """Hub id or local folder of a diffusers text-to-video pipeline (ZeroScope, ModelScope)."""
    loading: ModelLoadingConfig = param(default_factory=ModelLoadingConfig)
    """Weight source, dtype and attention kernel of the UNet3D, VAE and text encoder."""
    height: int = param(320, ge=8)
    """Frame height the model scores (ZeroScope v2 576w: 320)."""
    width: int = param(576, ge=8)
    """Frame width the model scores (ZeroScope v2 576w: 576)."""
    distill: DistillationConfig = param(default_factory=DistillationConfig)
    """Scale 100 from the text prediction, w = 1 − ᾱ_t, t in [0.02, 0.98] (4D-fy)."""
    prompt: PromptConfig = param(default_factory=lambda: PromptConfig(view_dependent=False))
    """Negative prompt; view suffixes off (the motion prompt is used as given)."""
    vae: VaeEncodeConfig = param(default_factory=lambda: VaeEncodeConfig(chunk_size=1))
    """VAE encoding: one frame per call by default; ``frames_with_grad`` for less memory."""
    native_frames: int | None = param(None, ge=2)
    """Frames of the clips the model was trained on, the dynamic stage's default window;
    None: from ``model`` (ModelScope 16, otherwise ZeroScope v2 576w's 24)."""
    seed: int | None = 0
    """Seed of the guidance's timestep and noise draws; None: torch's global RNG."""


class VideoSDS(LatentScoreDistillation):
    """Score distillation of rendered videos (B, L, H, W, 3), L ≥ 2."""

    modality = "video"

    def __init__(
        self, components: DiffusionComponents, prompt: str, config: VideoSDSConfig
    ) -> None:
        super().__init__(components, config.distill, config.vae, config.precision, config.seed)
        self.config = config
        set_attention_backend(components.unet, config.attention)
        self.prompts = PromptEmbeddings.encode(
            prompt, config.prompt, components.tokenizer, components.text_encoder
        )
        components.text_encoder = None

    @property
    def native_frames(self) -> int:
        return native_frames(self.config)

    def on_device_change(self, device: torch.device) -> None:
        self.prompts = self.prompts.to(device)

    def __call__(self, inputs: GuidanceInput) -> GuidanceOutput:
        check_frames(inputs.frames, "video SDS")
        b, length = inputs.frames.shape[:2]
        if length < 2:
            raise ConfigError(f"video SDS scores videos of at least 2 frames, got L={length}")
        self.ensure_device(inputs.frames.device)
        frames = inputs.frames.reshape(b * length, *inputs.frames.shape[2:]).permute(0, 3, 1, 2)
        images = resize_images(frames, (self.config.height, self.config.width))
        per_frame = self.encode(images)  # (B·L, 4, h, w)
        latents = per_frame.reshape(b, length, *per_frame.shape[1:]).permute(
            0, 2, 1, 3, 4
        )  # (B, 4, L, h, w)
        text, uncond = self.prompts.select(None, None, b, view_dependent=False)
        unet, dtype = self.components.unet, self.weight_dtype
        context = torch.cat([text, uncond]).to(dtype)

        def predict(noisy: Tensor, t: Tensor) -> Tensor:
            return unet(noisy.to(dtype), t, encoder_hidden_states=context).sample

        step = self.step(latents, predict, inputs.progress)
        grad = sds_gradient(step.eps, step.noise, step.weight, self.distill.grad_clip)
        loss = surrogate_loss(latents, grad)
        return GuidanceOutput(loss, step_logs(step, grad, loss_sds_video=loss.detach()))


def native_frames(config: VideoSDSConfig) -> int:
    """The frames of the clips ``config``'s model was trained on (``native_frames``, else
    ModelScope's 16, else ZeroScope v2 576w's 24): the dynamic stage's default window."""
    if config.native_frames is not None:
        return config.native_frames
    from textmesh4d.guidance.random_weights import is_modelscope

    return 16 if is_modelscope(config.model.lower()) else 24
