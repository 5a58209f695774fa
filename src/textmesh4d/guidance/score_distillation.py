"""The score-distillation core shared by every diffusion prior.

Score distillation (SDS, DreamFusion) turns a frozen text-conditioned diffusion model into
a loss on rendered images: encode the render to latents x, draw a timestep t and noise ε,
noise the latents to x_t = √ᾱ_t·x + √(1−ᾱ_t)·ε, let the model predict ε̂ with
classifier-free guidance, and push x along

    grad = w(t)·(ε̂ − ε)

through the surrogate loss ½‖x − sg(x − grad)‖²/B, whose gradient with respect to x is
exactly grad/B. Every prior (Stable Diffusion, MVDream, VSD, video) is a small file that
prepares its latents and conditioning and calls the functions here: timestep ranges with
annealing (:class:`TimestepSchedule`), the two classifier-free-guidance conventions in use
(:class:`CFGConvention`), the weightings w(t) (:class:`Weighting`), gradient clipping and
``nan_to_num``, VAE encoding with gradient (chunked, optionally checkpointed or with only
some frames differentiated, :class:`VaeEncodeConfig`), weight precision
(:class:`Precision`) and the attention kernel (:class:`AttentionBackend`).
"""

from __future__ import annotations

import contextlib
import enum
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.checkpoint import checkpoint as activation_checkpoint

from textmesh4d.config import param
from textmesh4d.errors import ConfigError
from textmesh4d.guidance.base import Guidance


class CFGConvention(enum.Enum):
    """How classifier-free guidance combines the text and unconditional predictions."""

    FROM_TEXT = "from_text"
    """ε̂ = ε_text + s·(ε_text − ε_uncond) = (1+s)·ε_text − s·ε_uncond (threestudio SDS, 4D-fy video)."""
    FROM_UNCOND = "from_uncond"
    """ε̂ = ε_uncond + s·(ε_text − ε_uncond) (diffusers pipelines, MVDream, VSD)."""


class Weighting(enum.Enum):
    """The weight w(t) of the SDS gradient w(t)·(ε̂ − ε)."""

    SDS = "sds"
    """w = 1 − ᾱ_t (DreamFusion)."""
    UNIFORM = "uniform"
    """w = 1."""
    FANTASIA3D = "fantasia3d"
    """w = √ᾱ_t·(1 − ᾱ_t)."""


class Precision(enum.Enum):
    """Floating-point type of the frozen model weights."""

    AUTO = "auto"
    """fp16 on CUDA, fp32 elsewhere (CPU kernels for half precision are slow or missing)."""
    FP32 = "fp32"
    FP16 = "fp16"
    BF16 = "bf16"


class AttentionBackend(enum.Enum):
    """Attention kernel of the diffusion UNets."""

    SDPA = "sdpa"
    """torch's scaled_dot_product_attention (flash / memory-efficient kernels on CUDA)."""
    XFORMERS = "xformers"
    """xformers' memory-efficient attention (needs the xformers package)."""
    MATH = "math"
    """softmax(q·kᵀ·scale)·v in the original ldm code's order of operations (guidance/attention.py):
    bit for bit with MVDream's own UNet on the CPU; slower, more memory."""


class WeightSource(enum.Enum):
    """Where a prior's weights come from."""

    PRETRAINED = "pretrained"
    """Published weights, loaded by hub id or local path (see guidance/models.py)."""
    TINY_RANDOM = "tiny-random"
    """Tiny random-weight models of the same architecture built from config (tests, cpu-tiny)."""
    RANDOM = "random"
    """The published architecture at full size with seeded random weights, built from the
    config files shipped in guidance/model_configs (guidance/random_weights.py): nothing is
    downloaded (paper-rehearsal)."""

    @property
    def is_random(self) -> bool:
        """True for both random sources (outputs carry no meaning)."""
        return self is not WeightSource.PRETRAINED


@dataclass
class TimestepSchedule:
    """The range [t_min, t_max] (fractions of the training timesteps) that t is drawn from.

    Both bounds move linearly from their start to their end value between the fractions
    ``anneal_start`` and ``anneal_end`` of the run, and stay constant outside; with
    ``anneal_start == anneal_end`` they jump at that point. Example: ProlificDreamer's
    upper bound 0.98 → 0.5 at step 5000 of 10000 is ``max_start=0.98, max_end=0.5,
    anneal_start=anneal_end=0.5``.
    """

    min_start: float = param(0.02, ge=0.0, le=1.0)
    """Lower bound of t / T at the start of the run."""
    max_start: float = param(0.98, ge=0.0, le=1.0)
    """Upper bound of t / T at the start of the run."""
    min_end: float = param(0.02, ge=0.0, le=1.0)
    """Lower bound of t / T at the end of annealing."""
    max_end: float = param(0.98, ge=0.0, le=1.0)
    """Upper bound of t / T at the end of annealing."""
    anneal_start: float = param(0.0, ge=0.0, le=1.0)
    """Fraction of the run at which the bounds begin to move."""
    anneal_end: float = param(1.0, ge=0.0, le=1.0)
    """Fraction of the run at which the bounds reach their end values."""

    def check(self) -> None:
        if self.min_start > self.max_start or self.min_end > self.max_end:
            raise ConfigError("timestep schedule: the lower bound must not exceed the upper bound")
        if self.anneal_start > self.anneal_end:
            raise ConfigError("timestep schedule: anneal_start must not be after anneal_end")

    def bounds(self, progress: float) -> tuple[float, float]:
        """(t_min / T, t_max / T) at ``progress`` = step / max_steps in [0, 1]."""
        if progress <= self.anneal_start:
            u = 0.0
        elif progress >= self.anneal_end:
            u = 1.0
        else:
            u = (progress - self.anneal_start) / (self.anneal_end - self.anneal_start)
        lo = self.min_start + u * (self.min_end - self.min_start)
        hi = self.max_start + u * (self.max_end - self.max_start)
        return lo, hi

    def integer_range(self, progress: float, num_train_timesteps: int) -> tuple[int, int]:
        """Inclusive integer range (lo, hi) of t at ``progress`` (t = int(T·fraction))."""
        lo, hi = self.bounds(progress)
        lo_t = int(num_train_timesteps * lo)
        hi_t = min(int(num_train_timesteps * hi), num_train_timesteps - 1)
        return min(lo_t, hi_t), hi_t


@dataclass
class DistillationConfig:
    """The score-distillation settings every prior shares."""

    guidance_scale: float = param(100.0, ge=0.0)
    """Classifier-free guidance scale s."""
    cfg: CFGConvention = CFGConvention.FROM_TEXT
    """How s combines the text and unconditional predictions (see CFGConvention)."""
    weighting: Weighting = Weighting.SDS
    """The weight w(t) of the gradient."""
    timesteps: TimestepSchedule = param(default_factory=TimestepSchedule)
    """Range t is drawn from, and how it anneals over the run."""
    shared_timestep: bool = False
    """Draw one t for the whole batch (MVDream) instead of one per item."""
    grad_clip: float | None = param(None, gt=0.0)
    """Clamp each gradient element to ±grad_clip (after nan_to_num); None: no clamp."""


@dataclass
class VaeEncodeConfig:
    """How renders are encoded to latents (with gradient through the VAE encoder)."""

    chunk_size: int | None = param(None, ge=1)
    """Images per encoder call; None encodes all at once. Bounds the forward's peak memory."""
    frames_with_grad: int | None = param(None, ge=1)
    """Differentiate only this many randomly chosen images; the others are encoded without
    gradient (the lower-memory path for videos, as 4D-fy's ``low_ram_vae``). None: all."""
    checkpoint: bool = False
    """Recompute each chunk's encoder activations in the backward pass instead of storing
    them (activation checkpointing): lower memory for one extra encoder forward."""
    checkpoint_auto: bool = False
    """With ``checkpoint``: recompute only when the device's free memory cannot hold the
    activations of every image with gradient (guidance/vae_memory.py); otherwise keep them
    and save the extra forwards. The same values and gradients either way."""
    sample_posterior: bool = True
    """Sample the encoder's latent distribution (as SDS implementations do); False: its mean."""


@dataclass
class DiffusionComponents:
    """The parts of a latent diffusion model that score distillation uses."""

    unet: torch.nn.Module
    """Noise predictor: UNet2DConditionModel (images) or UNet3DConditionModel (videos)."""
    vae: torch.nn.Module
    """AutoencoderKL; its config's scaling_factor scales the latents."""
    alphas_cumprod: Tensor
    """(T,) float: ᾱ_t of the training noise schedule."""
    prediction_type: str
    """What the UNet predicts: "epsilon" or "v_prediction"."""
    tokenizer: Any
    """CLIP tokenizer of the text encoder."""
    text_encoder: torch.nn.Module | None
    """CLIPTextModel; dropped (None) once the prompts are encoded."""
    source: str
    """Hub id or local path the weights came from, or a description of tiny random weights."""
    random_weights: bool
    """True for tiny random-weight models: outputs are not meaningful."""

    @property
    def num_train_timesteps(self) -> int:
        return int(self.alphas_cumprod.shape[0])

    @property
    def vae_scale_factor(self) -> int:
        """Image pixels per latent pixel along each axis."""
        return 2 ** (len(self.vae.config.block_out_channels) - 1)


# ----------------------------------------------------------------------- pure functions
@contextlib.contextmanager
def seeded(seed: int | None) -> Iterator[None]:
    """Run the body with torch's CPU RNG seeded (None: unseeded), restoring the caller's RNG after."""
    if seed is None:
        yield
        return
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def resolve_dtype(precision: Precision, device: torch.device | str) -> torch.dtype:
    """The weight dtype for ``precision`` on ``device`` (AUTO: fp16 on CUDA, else fp32)."""
    device = torch.device(device)
    if precision is Precision.AUTO:
        return torch.float16 if device.type == "cuda" else torch.float32
    return {
        Precision.FP32: torch.float32,
        Precision.FP16: torch.float16,
        Precision.BF16: torch.bfloat16,
    }[precision]


def sample_timesteps(
    schedule: TimestepSchedule,
    progress: float,
    batch: int,
    num_train_timesteps: int,
    *,
    shared: bool = False,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> Tensor:
    """(batch,) long timesteps drawn uniformly from the schedule's inclusive range at ``progress``.

    ``shared`` draws one t for all items. Drawn on the CPU (``generator`` is a CPU generator)
    so a seed gives the same timesteps on every device.
    """
    lo, hi = schedule.integer_range(progress, num_train_timesteps)
    t = torch.randint(lo, hi + 1, (1 if shared else batch,), generator=generator)
    return t.expand(batch).to(device) if shared else t.to(device)


def randn_like(x: Tensor, generator: torch.Generator | None) -> Tensor:
    """Standard normal noise shaped as ``x``, drawn on the CPU for device-independent seeds."""
    return torch.randn(x.shape, generator=generator, dtype=torch.float32).to(
        device=x.device, dtype=x.dtype
    )


def per_item(values: Tensor, like: Tensor) -> Tensor:
    """(B,) values viewed as (B,1,...,1) to broadcast against ``like`` (B,...)."""
    return values.reshape((-1,) + (1,) * (like.ndim - 1)).to(like.dtype)


def noise_latents(latents: Tensor, noise: Tensor, alpha_bar: Tensor) -> Tensor:
    """x_t = √ᾱ·x + √(1−ᾱ)·ε for latents (B,...) and ᾱ (B,)."""
    a = per_item(alpha_bar, latents)
    return a.sqrt() * latents + (1.0 - a).sqrt() * noise


def to_epsilon(
    prediction: Tensor, noisy: Tensor, alpha_bar: Tensor, prediction_type: str
) -> Tensor:
    """The model output as a noise prediction ε (v-prediction: ε = √(1−ᾱ)·x_t + √ᾱ·v)."""
    if prediction_type == "epsilon":
        return prediction
    if prediction_type == "v_prediction":
        a = per_item(alpha_bar, noisy)
        return (1.0 - a).sqrt() * noisy + a.sqrt() * prediction
    raise ConfigError(f"unsupported prediction type {prediction_type!r} (epsilon or v_prediction)")


def predict_x0(noisy: Tensor, eps: Tensor, alpha_bar: Tensor) -> Tensor:
    """x̂_0 = √(1/ᾱ)·x_t − √(1/ᾱ − 1)·ε."""
    a = per_item(alpha_bar, noisy)
    return (1.0 / a).sqrt() * noisy - (1.0 / a - 1.0).sqrt() * eps


def combine_cfg(
    eps_text: Tensor, eps_uncond: Tensor, scale: float, convention: CFGConvention
) -> Tensor:
    """Classifier-free guidance of the two predictions (same shapes) with scale ``scale``."""
    base = eps_text if convention is CFGConvention.FROM_TEXT else eps_uncond
    return base + scale * (eps_text - eps_uncond)


def sds_weights(alpha_bar: Tensor, weighting: Weighting) -> Tensor:
    """w(t) (B,) from ᾱ_t (B,)."""
    if weighting is Weighting.SDS:
        return 1.0 - alpha_bar
    if weighting is Weighting.UNIFORM:
        return torch.ones_like(alpha_bar)
    return alpha_bar.sqrt() * (1.0 - alpha_bar)


def sds_gradient(
    eps: Tensor, target: Tensor, weight: Tensor, grad_clip: float | None = None
) -> Tensor:
    """w·(ε̂ − target) (B,...) with NaN/inf replaced by 0 and elements clamped to ±grad_clip."""
    grad = per_item(weight, eps) * (eps - target)
    grad = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
    if grad_clip is not None:
        grad = grad.clamp(-grad_clip, grad_clip)
    return grad


def surrogate_loss(latents: Tensor, grad: Tensor) -> Tensor:
    """½‖x − sg(x − grad)‖² / B: a scalar whose gradient w.r.t. ``latents`` (B,...) is grad/B."""
    target = (latents - grad).detach()
    return 0.5 * (latents.float() - target.float()).pow(2).sum() / latents.shape[0]


def resize_images(images: Tensor, size: tuple[int, int]) -> Tensor:
    """(N,3,H,W) images resized bilinearly (align_corners=False) to ``size`` = (h, w)."""
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    return F.interpolate(images, size=size, mode="bilinear", align_corners=False)


def _memory_format(x: Tensor) -> torch.memory_format:
    """channels_last for a 4-D tensor (or view) whose channels vary fastest, else contiguous."""
    if x.ndim == 4 and x.shape[1] > 1 and x.stride(1) < x.stride(3):
        return torch.channels_last
    return torch.contiguous_format


def encode_images(
    vae: torch.nn.Module,
    images: Tensor,
    config: VaeEncodeConfig,
    generator: torch.Generator | None = None,
    draw_noise: Callable[[Tensor], Tensor] | None = None,
) -> Tensor:
    """Latents (N,C,h,w) ×scaling_factor of images (N,3,H,W) in [0, 1], differentiable.

    Encodes in chunks of ``config.chunk_size``; with ``frames_with_grad = k`` only k randomly
    chosen images carry gradient; with ``checkpoint`` the encoder's activations are
    recomputed in the backward pass. The posterior sample is mean + std·ε with
    ε = ``draw_noise(mean)`` (N,C,h,w), by default N(0, 1) from ``generator``. Returns
    float32 whatever the VAE's dtype.
    """
    n = images.shape[0]
    dtype = next(vae.parameters()).dtype
    scale = float(vae.config.scaling_factor)
    with_grad = torch.ones(n, dtype=torch.bool)
    if config.frames_with_grad is not None and config.frames_with_grad < n:
        with_grad[:] = False
        with_grad[torch.randperm(n, generator=generator)[: config.frames_with_grad]] = True
    chunk = config.chunk_size or n
    recompute = config.checkpoint
    if recompute and config.checkpoint_auto and images.requires_grad:
        from textmesh4d.guidance.vae_memory import keep_activations

        recompute = not keep_activations(vae, images, int(with_grad.sum()))

    def moments(x: Tensor) -> tuple[Tensor, Tensor]:
        dist = vae.encode(x).latent_dist
        return dist.mean, dist.std

    # images with and without gradient are encoded in separate calls, so that the
    # no-gradient ones keep no activations for the backward pass
    pieces: dict[int, tuple[Tensor, Tensor]] = {}
    for differentiable in (True, False):
        index = torch.nonzero(with_grad == differentiable).flatten()
        for start in range(0, index.numel(), chunk):
            ids = index[start : start + chunk]
            x = (images[ids.to(images.device)] * 2.0 - 1.0).to(dtype)
            if differentiable and torch.is_grad_enabled() and images.requires_grad and recompute:
                mean, std = activation_checkpoint(moments, x, use_reentrant=False)
            elif differentiable:
                mean, std = moments(x)
            else:
                with torch.no_grad():
                    mean, std = moments(x)
            for k, i in enumerate(ids.tolist()):
                pieces[i] = (mean[k].float(), std[k].float())
            layout = _memory_format(mean)
    # the latents keep the layout the VAE gave (channels_last for renders permuted from
    # (N,H,W,3)), as one direct encode would: the UNet's CPU kernels round per layout
    mean = torch.stack([pieces[i][0] for i in range(n)]).contiguous(memory_format=layout)
    std = torch.stack([pieces[i][1] for i in range(n)]).contiguous(memory_format=layout)
    if config.sample_posterior:
        noise = draw_noise(mean) if draw_noise is not None else randn_like(mean, generator)
        latents = mean + std * noise.to(mean)
    else:
        latents = mean
    return latents * scale


def set_attention_backend(unet: torch.nn.Module, backend: AttentionBackend) -> None:
    """Use ``backend`` in every attention layer of a diffusers UNet (before custom processors)."""
    if backend is AttentionBackend.XFORMERS:
        try:
            import xformers  # noqa: F401
        except ImportError:
            raise ConfigError(
                "attention=xformers needs the xformers package (pip install xformers)"
            ) from None
        unet.enable_xformers_memory_efficient_attention()
    elif backend is AttentionBackend.MATH:
        from textmesh4d.guidance.attention import MathAttnProcessor

        unet.set_attn_processor(MathAttnProcessor())
    else:
        from diffusers.models.attention_processor import AttnProcessor2_0

        unet.set_attn_processor(AttnProcessor2_0())


def place(
    module: torch.nn.Module, device: torch.device | str, dtype: torch.dtype | None = None
) -> torch.nn.Module:
    """Move ``module`` to ``device`` and cast it to ``dtype``, each only where it differs."""
    current = next(module.parameters())
    if dtype is not None and current.dtype != dtype:
        module.to(dtype=dtype)
    if current.device != torch.device(device):
        module.to(device=device)
    return module


def freeze(module: torch.nn.Module) -> torch.nn.Module:
    """``module`` in eval mode with every parameter's requires_grad off."""
    module.eval()
    module.requires_grad_(False)
    return module


# ----------------------------------------------------------------------- one distillation step
@dataclass
class DistillationStep:
    """The quantities of one score-distillation step (kept for losses built on top of it)."""

    latents: Tensor
    """x (B,...): the encoded renders, differentiable."""
    t: Tensor
    """(B,) long timesteps."""
    noise: Tensor
    """ε (B,...) added to the latents."""
    noisy: Tensor
    """x_t (B,...)."""
    alpha_bar: Tensor
    """ᾱ_t (B,) float32."""
    eps_text: Tensor
    """ε predicted with the prompt (B,...)."""
    eps_uncond: Tensor
    """ε predicted with the negative/empty prompt (B,...)."""
    eps: Tensor
    """ε̂, the classifier-free guided prediction (B,...)."""
    weight: Tensor
    """w(t) (B,)."""


#: predict(x_t (2B,...), t (2B,)) → model output (2B,...), items ordered [text half, uncond half].
Predictor = Callable[[Tensor, Tensor], Tensor]


def distillation_step(
    latents: Tensor,
    predict: Predictor,
    components: DiffusionComponents,
    config: DistillationConfig,
    progress: float,
    generator: torch.Generator | None = None,
    *,
    t: Tensor | None = None,
    noise: Tensor | None = None,
) -> DistillationStep:
    """Noise ``latents`` (B,...), query ``predict`` on [x_t, x_t] without gradient, apply CFG.

    ``t`` (B,) long and ``noise`` ε (B,...) are drawn from ``generator`` (t first) unless given.
    """
    b = latents.shape[0]
    if t is None:
        t = sample_timesteps(
            config.timesteps,
            progress,
            b,
            components.num_train_timesteps,
            shared=config.shared_timestep,
            generator=generator,
            device=latents.device,
        )
    t = t.to(latents.device)
    alpha_bar = components.alphas_cumprod.to(latents.device, torch.float32)[t]
    if noise is None:
        noise = randn_like(latents.detach(), generator)
    noise = noise.to(latents.device, latents.dtype)
    with torch.no_grad():
        noisy = noise_latents(latents.detach(), noise, alpha_bar)
        out = predict(torch.cat([noisy, noisy]), torch.cat([t, t])).float()
        out = to_epsilon(
            out,
            torch.cat([noisy, noisy]),
            torch.cat([alpha_bar, alpha_bar]),
            components.prediction_type,
        )
        eps_text, eps_uncond = out.chunk(2)
        eps = combine_cfg(eps_text, eps_uncond, config.guidance_scale, config.cfg)
    weight = sds_weights(alpha_bar, config.weighting)
    return DistillationStep(latents, t, noise, noisy, alpha_bar, eps_text, eps_uncond, eps, weight)


def step_logs(step: DistillationStep, grad: Tensor, **extra: float) -> dict[str, float]:
    """Values worth logging for one step: mean t, gradient norm, plus ``extra``."""
    logs = {"t": float(step.t.float().mean()), "grad_norm": float(grad.norm())}
    logs.update({k: float(v) for k, v in extra.items()})
    return {k: v for k, v in logs.items() if math.isfinite(v)}


# ----------------------------------------------------------------------- base class of the priors
class LatentScoreDistillation(Guidance):
    """Shared plumbing of the latent-diffusion priors: devices, dtypes, seeds, encoding.

    Models are moved to the device of the frames they are given (and to the weight dtype
    of ``precision`` there) on the first call; the frozen weights receive no gradient.
    """

    def __init__(
        self,
        components: DiffusionComponents,
        distill: DistillationConfig,
        vae: VaeEncodeConfig,
        precision: Precision,
        seed: int | None,
    ) -> None:
        self.components = components
        self.distill = distill
        self.vae_config = vae
        self.precision = precision
        self.uses_random_weights = components.random_weights
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else None
        freeze(components.unet)
        freeze(components.vae)
        self._device: torch.device | None = None

    @property
    def weight_dtype(self) -> torch.dtype:
        return next(self.components.unet.parameters()).dtype

    def modules(self) -> list[torch.nn.Module]:
        """Every module to move with the guidance (subclasses add their own)."""
        return [self.components.unet, self.components.vae]

    def to(self, device: torch.device | str) -> LatentScoreDistillation:
        """Move the models to ``device`` with the weight dtype ``precision`` gives there."""
        device = torch.device(device)
        dtype = resolve_dtype(self.precision, device)
        for module in self.modules():
            place(module, device, dtype)
        self._device = next(self.components.unet.parameters()).device
        self.on_device_change(self._device)
        return self

    def on_device_change(self, device: torch.device) -> None:
        """Hook for subclasses holding tensors (prompt embeddings)."""

    def ensure_device(self, device: torch.device) -> None:
        if self._device != device:
            self.to(device)

    def encode(self, images: Tensor) -> Tensor:
        """Latents (N,4,h,w) float32 of images (N,3,h·f,w·f) in [0, 1]."""
        return encode_images(
            self.components.vae,
            images,
            self.vae_config,
            self.generator,
            draw_noise=self.draw_posterior_noise,
        )

    # The two draw_* methods are where a step's randomness comes from. They are the test
    # seam: a test overrides them on an instance to force given values (the public
    # implementations' stored t, ε and VAE posterior noise in tests/test_guidance_parity.py).
    def draw_posterior_noise(self, mean: Tensor) -> Tensor:
        """ε (N,C,h,w) of the VAE posterior sample mean + std·ε: N(0, 1) from the generator.

        Test seam: override on an instance to force a given ε (``mean`` gives the shape).
        """
        return randn_like(mean, self.generator)

    def draw_timesteps_and_noise(self, latents: Tensor, progress: float) -> tuple[Tensor, Tensor]:
        """t (B,) long and ε shaped as ``latents`` (B,...) for one step, t drawn first.

        Test seam: override on an instance to force given t and ε; the override also sees
        the step's latents (tests/test_guidance_parity.py does both).
        """
        t = sample_timesteps(
            self.distill.timesteps,
            progress,
            latents.shape[0],
            self.components.num_train_timesteps,
            shared=self.distill.shared_timestep,
            generator=self.generator,
            device=latents.device,
        )
        return t, randn_like(latents.detach(), self.generator)

    def step(self, latents: Tensor, predict: Predictor, progress: float) -> DistillationStep:
        """:func:`distillation_step` of ``latents`` (B,...) with t and ε from
        :meth:`draw_timesteps_and_noise`."""
        t, noise = self.draw_timesteps_and_noise(latents, progress)
        return distillation_step(
            latents, predict, self.components, self.distill, progress, t=t, noise=noise
        )

    def describe(self) -> dict:
        return {
            "guidance": type(self).__name__,
            "model": self.components.source,
            "random_weights": self.uses_random_weights,
            "guidance_scale": self.distill.guidance_scale,
            "cfg": self.distill.cfg.value,
            "weighting": self.distill.weighting.value,
            "dtype": str(self.weight_dtype).replace("torch.", ""),
        }
