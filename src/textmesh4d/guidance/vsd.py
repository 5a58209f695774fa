"""Variational score distillation (VSD, ProlificDreamer) with one particle.

Besides the frozen pretrained UNet, VSD trains a camera-conditioned LoRA of a diffusion
UNet on the current renders, so that it models the distribution of the renders; the
gradient pushes the latents from that distribution toward the text-conditioned one:

    grad = (1 − ᾱ_t)·(ε̂_pretrained − ε̂_lora)

with ε̂_pretrained guided at scale 7.5 (from the unconditional prediction, view-dependent
prompt) and ε̂_lora = ε_uncam + 1.0·(ε_cam − ε_uncam) (prompt without view suffix, the
camera zeroed in the unconditional half). The LoRA (rank 4 on to_q/k/v/out of every
attention layer, via peft) and a camera embedding Linear(16 → 4·C), SiLU, Linear added to
the time embedding are trained alongside the scene by the loss

    loss_lora = ‖UNet_lora(x_t, t, c2w) − ε‖² (mean), t ~ U{0..T−1}, latents detached,

with the camera zeroed with probability 0.1. :meth:`VSD.parameters` returns the LoRA and
camera-embedding parameters for the stage's optimizer (threestudio: lr 1e-4).

By default the LoRA sits on the pretrained UNet itself (adapters and camera embedding
switched off for the pretrained pass: one UNet in memory); ``lora_model`` names a separate
UNet instead (ProlificDreamer used SD 2.1 768, v-prediction).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import Tensor

from textmesh4d.config import param
from textmesh4d.guidance.base import GuidanceInput, GuidanceOutput
from textmesh4d.guidance.loading import ModelLoadingConfig, flat_loading_keys
from textmesh4d.guidance.prompts import PromptConfig, PromptEmbeddings
from textmesh4d.guidance.score_distillation import (
    CFGConvention,
    DiffusionComponents,
    DistillationConfig,
    LatentScoreDistillation,
    TimestepSchedule,
    VaeEncodeConfig,
    combine_cfg,
    freeze,
    noise_latents,
    per_item,
    randn_like,
    resize_images,
    sds_gradient,
    seeded,
    set_attention_backend,
    step_logs,
    surrogate_loss,
    to_epsilon,
)
from textmesh4d.guidance.sds import DEFAULT_SD_MODEL, check_frames, flatten_frames

LORA_TARGETS = ("to_q", "to_k", "to_v", "to_out.0")


def _vsd_distill() -> DistillationConfig:
    return DistillationConfig(
        guidance_scale=7.5,
        cfg=CFGConvention.FROM_UNCOND,
        timesteps=TimestepSchedule(
            min_start=0.02,
            min_end=0.02,
            max_start=0.98,
            max_end=0.5,
            anneal_start=0.5,
            anneal_end=0.5,
        ),
    )


@flat_loading_keys
@dataclass
class VSDConfig:
    """Variational score distillation with a camera-conditioned LoRA."""

    model: str = DEFAULT_SD_MODEL
    """Hub id or local folder of the pretrained Stable Diffusion pipeline."""
    lora_model: str | None = None
    """Pipeline whose UNet carries the LoRA; None: the pretrained UNet itself."""
    loading: ModelLoadingConfig = param(default_factory=ModelLoadingConfig)
    """Weight source, dtype of the frozen weights (the LoRA and camera embedding train in
    fp32) and attention kernel of the UNets."""
    resolution: int | None = param(None, ge=8)
    """Side of the square images scored; None: the model's native size."""
    distill: DistillationConfig = param(default_factory=_vsd_distill)
    """Pretrained branch: scale 7.5 from the unconditional prediction; t's upper bound 0.98 → 0.5 at mid-run."""
    guidance_scale_lora: float = param(1.0, ge=0.0)
    """Classifier-free scale of the LoRA branch over its camera-free prediction."""
    lora_rank: int = param(4, ge=1)
    """LoRA rank (down ~ N(0, 1/rank), up = 0 at start, scale 1)."""
    lora_camera_dropout: float = param(0.1, ge=0.0, le=1.0)
    """Probability of training the LoRA with the camera zeroed (its unconditional half)."""
    lambda_lora: float = param(1.0, ge=0.0)
    """Weight of the LoRA's denoising loss in the returned loss."""
    prompt: PromptConfig = param(default_factory=PromptConfig)
    """Negative prompt and view suffixes (pretrained branch)."""
    vae: VaeEncodeConfig = param(default_factory=VaeEncodeConfig)
    """Chunking and memory options of the VAE encoding."""
    seed: int | None = 0
    """Seed of the guidance's random draws; None: torch's global RNG."""


def add_camera_lora(unet: torch.nn.Module, rank: int, camera_dim: int = 16) -> torch.nn.Module:
    """Add a rank-``rank`` LoRA adapter (peft) to every attention projection of ``unet``;
    return a new camera embedding Linear(camera_dim → time_embed_dim), SiLU, Linear."""
    from diffusers.models.embeddings import TimestepEmbedding
    from peft import LoraConfig

    unet.add_adapter(
        LoraConfig(
            r=rank, lora_alpha=rank, init_lora_weights="gaussian", target_modules=list(LORA_TARGETS)
        ),
        adapter_name="vsd",
    )
    time_dim = unet.time_embedding.linear_2.out_features
    return TimestepEmbedding(camera_dim, time_dim)


class VSD(LatentScoreDistillation):
    """ProlificDreamer's VSD on B·L rendered frames (each an image)."""

    modality = "image"

    def __init__(
        self,
        components: DiffusionComponents,
        prompt: str,
        config: VSDConfig,
        lora_components: DiffusionComponents | None = None,
    ) -> None:
        super().__init__(components, config.distill, config.vae, config.precision, config.seed)
        self.config = config
        self.lora_components = lora_components
        set_attention_backend(components.unet, config.attention)
        self.prompts = PromptEmbeddings.encode(
            prompt, config.prompt, components.tokenizer, components.text_encoder
        )
        components.text_encoder = None
        self.lora_unet = (
            components.unet if lora_components is None else freeze(lora_components.unet)
        )
        if lora_components is not None:
            set_attention_backend(self.lora_unet, config.attention)
            self.uses_random_weights = self.uses_random_weights or lora_components.random_weights
        with seeded(config.seed):  # LoRA and camera-embedding initialization
            self.camera_embedding = add_camera_lora(self.lora_unet, config.lora_rank)
        self.lora_parameters = [p for n, p in self.lora_unet.named_parameters() if "lora_" in n]
        if lora_components is None:
            self._switch_adapter(False)
        else:
            self.lora_unet.class_embedding = self.camera_embedding
            self._switch_adapter(True)
        native = components.unet.config.sample_size * components.vae_scale_factor
        self.resolution = config.resolution or native

    def _switch_adapter(self, enabled: bool) -> None:
        """Turn the LoRA on or off; its parameters stay trainable either way (peft would
        freeze them in eval mode, and the UNet stays in eval mode)."""
        if enabled:
            self.lora_unet.enable_adapters()
        else:
            self.lora_unet.disable_adapters()
        for p in self.lora_parameters:
            p.requires_grad_(True)

    # ------------------------------------------------------------------ devices
    def modules(self) -> list[torch.nn.Module]:
        extra = [self.lora_unet] if self.lora_components is not None else []
        return super().modules() + extra

    def on_device_change(self, device: torch.device) -> None:
        self.prompts = self.prompts.to(device)
        self.camera_embedding.to(device=device, dtype=torch.float32)
        for p in self.lora_parameters:  # trained in fp32 whatever the frozen weights' dtype
            p.data = p.data.float()

    def parameters(self) -> list[Tensor]:
        """LoRA and camera-embedding parameters (train them with the guidance's own lr, e.g. 1e-4)."""
        return self.lora_parameters + list(self.camera_embedding.parameters())

    @contextlib.contextmanager
    def lora_mode(self) -> Iterator[torch.nn.Module]:
        """The LoRA UNet with its adapter and camera embedding switched on."""
        shared = self.lora_components is None
        if shared:
            self._switch_adapter(True)
            self.lora_unet.class_embedding = self.camera_embedding
        try:
            yield self.lora_unet
        finally:
            if shared:
                self._switch_adapter(False)
                self.lora_unet.class_embedding = None

    @property
    def lora_prediction_type(self) -> str:
        return (self.lora_components or self.components).prediction_type

    @property
    def lora_alphas(self) -> Tensor:
        return (self.lora_components or self.components).alphas_cumprod

    # ------------------------------------------------------------------ the step
    def __call__(self, inputs: GuidanceInput) -> GuidanceOutput:
        check_frames(inputs.frames, "VSD")
        self.ensure_device(inputs.frames.device)
        frames, elevation, azimuth = flatten_frames(inputs)
        b = frames.shape[0]
        images = resize_images(frames.permute(0, 3, 1, 2), (self.resolution, self.resolution))
        latents = self.encode(images)
        text, uncond = self.prompts.select(elevation, azimuth, b)
        unet, dtype = self.components.unet, self.weight_dtype
        context = torch.cat([text, uncond]).to(dtype)

        def predict(noisy: Tensor, t: Tensor) -> Tensor:
            return unet(noisy.to(dtype), t, encoder_hidden_states=context).sample

        step = self.step(latents, predict, inputs.progress)
        length = inputs.frames.shape[1]
        camera = (
            inputs.cameras.c2w.to(latents.device, torch.float32)
            .repeat_interleave(length, 0)
            .reshape(b, 16)
        )
        plain = self.prompts.text.expand(b, -1, -1).to(dtype)
        with torch.no_grad(), self.lora_mode() as lora:
            noisy2 = torch.cat([step.noisy, step.noisy])
            out = lora(
                noisy2.to(dtype),
                torch.cat([step.t, step.t]),
                encoder_hidden_states=torch.cat([plain, plain]),
                class_labels=torch.cat([camera, torch.zeros_like(camera)]),
            ).sample.float()
            out = to_epsilon(
                out, noisy2, torch.cat([step.alpha_bar, step.alpha_bar]), self.lora_prediction_type
            )
            eps_cam, eps_uncam = out.chunk(2)
            eps_lora = combine_cfg(
                eps_cam, eps_uncam, self.config.guidance_scale_lora, CFGConvention.FROM_UNCOND
            )
        grad = sds_gradient(step.eps, eps_lora, step.weight, self.distill.grad_clip)
        loss_vsd = surrogate_loss(latents, grad)
        loss_lora = self.lora_loss(latents.detach(), camera, plain)
        loss = loss_vsd + self.config.lambda_lora * loss_lora
        return GuidanceOutput(
            loss, step_logs(step, grad, loss_vsd=loss_vsd.detach(), loss_lora=loss_lora.detach())
        )

    def lora_loss(self, latents: Tensor, camera: Tensor, text: Tensor) -> Tensor:
        """Denoising loss of the LoRA UNet on the (detached) latents (B,4,h,w), t over the full range."""
        b = latents.shape[0]
        alphas = self.lora_alphas.to(latents.device, torch.float32)
        t = torch.randint(0, alphas.shape[0], (b,), generator=self.generator).to(latents.device)
        noise = randn_like(latents, self.generator)
        alpha_bar = alphas[t]
        noisy = noise_latents(latents, noise, alpha_bar)
        if self.lora_prediction_type == "v_prediction":
            a = per_item(alpha_bar, latents)
            target = a.sqrt() * noise - (1.0 - a).sqrt() * latents
        else:
            target = noise
        if float(torch.rand((), generator=self.generator)) < self.config.lora_camera_dropout:
            camera = torch.zeros_like(camera)
        with self.lora_mode() as lora:
            pred = lora(
                noisy.to(self.weight_dtype), t, encoder_hidden_states=text, class_labels=camera
            ).sample
        return torch.nn.functional.mse_loss(pred.float(), target.float())

    def describe(self) -> dict:
        info = super().describe()
        info.update(
            lora_rank=self.config.lora_rank, lora_model=self.config.lora_model or self.config.model
        )
        return info
