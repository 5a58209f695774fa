"""MVDream score distillation: 4 camera-conditioned views scored jointly (3D-aware SDS).

MVDream's UNet is Stable Diffusion 2.1's with two changes (PRIORS-FACTS §1), both built
here on diffusers blocks:

- a camera embedding, Linear(16 → 1280), SiLU, Linear(1280 → 1280), whose output is
  added to the time embedding — diffusers' ``class_embed_type="projection"`` with
  ``projection_class_embeddings_input_dim=16`` is exactly that module at exactly that place;
- self-attention (``attn1``) of every transformer block attends across the 4 views of an
  object (:class:`MultiViewAttnProcessor`); cross-attention and feed-forward stay per view.

The published checkpoint ``sd-v2.1-base-4view.pt`` keeps the original ldm key layout;
:func:`convert_ldm_unet` maps it onto the diffusers module names (docs/guidance.md lists
the mapping). The VAE, text encoder (HF CLIPTextModel, 23 layers) and noise schedule come
from Stable Diffusion 2.1 base, as in MVDream's threestudio guidance.

The camera input is the matrix MVDream-threestudio feeds the UNet: our OpenGL y-up c2w
rotated into threestudio's z-up world (our (x, y, z) → (z, x, y)), translation scaled to
unit length, flattened row-major to 16 values. Our azimuth a is therefore MVDream's
``get_camera`` azimuth a + 90°: our front camera (azimuth 0, on +Z) is MVDream's
azimuth-90 camera, where MVDream-threestudio puts threestudio's (and so Stable
Diffusion's view-dependent prompts') front view.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from textmesh4d.config import param
from textmesh4d.errors import ConfigError, ModelNotAvailableError
from textmesh4d.guidance.attention import MathAttnProcessor
from textmesh4d.guidance.base import CameraProposal, GuidanceInput, GuidanceOutput
from textmesh4d.guidance.loading import ModelLoadingConfig, flat_loading_keys
from textmesh4d.guidance.models import load_diffusion_components, resolve_file, resolve_folder
from textmesh4d.guidance.prompts import PromptConfig, PromptEmbeddings
from textmesh4d.guidance.score_distillation import (
    CFGConvention,
    DiffusionComponents,
    DistillationConfig,
    LatentScoreDistillation,
    TimestepSchedule,
    VaeEncodeConfig,
    predict_x0,
    resize_images,
    sds_gradient,
    set_attention_backend,
    step_logs,
    surrogate_loss,
)
from textmesh4d.guidance.sds import DEFAULT_SD_MODEL, check_frames, flatten_frames
from textmesh4d.render.camera import Cameras

#: Our +Y-up world (front on +Z) into threestudio's +Z-up world (front on +X), left-multiplied:
#: (x, y, z) → (z, x, y). MVDream's own ``get_camera`` (blender_coord) maps its y-up world
#: by (x, y, z) → (x, −z, y) instead, which puts its azimuth a at threestudio's a − 90°.
TO_MVDREAM_WORLD = (
    (0.0, 0.0, 1.0, 0.0),
    (1.0, 0.0, 0.0, 0.0),
    (0.0, 1.0, 0.0, 0.0),
    (0.0, 0.0, 0.0, 1.0),
)
LDM_UNET_PREFIX = "model.diffusion_model."


def mvdream_camera(c2w: Tensor) -> Tensor:
    """MVDream's camera input (B, 16) of our OpenGL y-up camera-to-world matrices (B, 4, 4).

    TO_MVDREAM_WORLD @ c2w, its translation divided by (‖t‖ + 1e-8), flattened row-major
    (bottom row included). Our orbit camera at (elevation e, azimuth a) gives MVDream's
    ``get_camera`` vector at (e, a + 90°), threestudio's c2w at (e, a). Does not modify ``c2w``.
    """
    m = torch.as_tensor(TO_MVDREAM_WORLD, dtype=c2w.dtype, device=c2w.device) @ c2w
    t = m[:, :3, 3]
    m = torch.cat([m[:, :3, :3], (t / (t.norm(dim=-1, keepdim=True) + 1e-8))[..., None]], -1)
    m = torch.cat([m, c2w.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(len(c2w), 1, 4)], 1)
    return m.reshape(-1, 16)


class MultiViewAttnProcessor:
    """Self-attention over the tokens of all ``num_views`` views of each object.

    Hidden states (B·V, N, C), views of one object contiguous, are folded to (B, V·N, C) for
    ``inner`` — plain attention over the folded tokens: torch's SDPA (diffusers'
    ``AttnProcessor2_0``) by default, or :class:`~textmesh4d.guidance.attention.MathAttnProcessor`
    (the original code's numerics) — and unfolded; with ``encoder_hidden_states`` given
    (cross-attention) each view attends on its own.
    """

    def __init__(self, num_views: int = 4, inner=None) -> None:
        from diffusers.models.attention_processor import AttnProcessor2_0

        self.num_views = num_views
        self.inner = inner if inner is not None else AttnProcessor2_0()

    def __call__(
        self,
        attn,
        hidden_states: Tensor,
        encoder_hidden_states: Tensor | None = None,
        attention_mask=None,
        temb=None,
        **kwargs,
    ) -> Tensor:
        if encoder_hidden_states is not None:
            return self.inner(attn, hidden_states, encoder_hidden_states, attention_mask, temb)
        views = self.num_views
        bv, n, c = hidden_states.shape
        if bv % views:
            raise ConfigError(
                f"multi-view attention needs a batch that is a multiple of {views} views, got {bv}"
            )
        folded = hidden_states.reshape(bv // views, views * n, c)
        return self.inner(attn, folded, None, attention_mask, temb).reshape(bv, n, -1)


def set_multiview_attention(unet: torch.nn.Module, num_views: int) -> None:
    """Multi-view processors on every self-attention (attn1); the others are kept.

    Each keeps the kernel set before: :class:`MathAttnProcessor` layers get the math kernel.
    """
    processors = {
        name: MultiViewAttnProcessor(
            num_views, processor if isinstance(processor, MathAttnProcessor) else None
        )
        if name.endswith("attn1.processor")
        else processor
        for name, processor in unet.attn_processors.items()
    }
    unet.set_attn_processor(processors)


# ----------------------------------------------------------------------- ldm checkpoint layout
_RESNET_RENAMES = {
    "in_layers.0": "norm1",
    "in_layers.2": "conv1",
    "emb_layers.1": "time_emb_proj",
    "out_layers.0": "norm2",
    "out_layers.3": "conv2",
    "skip_connection": "conv_shortcut",
}


def ldm_unet_prefixes(config) -> dict[str, str]:
    """ldm module prefix → diffusers module prefix for a UNet2DConditionModel ``config``.

    ldm numbers the encoder ``input_blocks.k`` (k = 1 + level·(n+1) + layer, each ``.0`` a
    ResBlock and ``.1`` a transformer; ``input_blocks.(level+1)·(n+1).0.op`` the
    downsampler), the decoder ``output_blocks.k`` (k = level·(n+1) + layer, n+1 layers per
    level, the upsampler after the transformer if any), and ``middle_block.0/1/2``.
    """
    n = int(config.layers_per_block)
    levels = len(config.block_out_channels)
    pairs = {
        "time_embed.0": "time_embedding.linear_1",
        "time_embed.2": "time_embedding.linear_2",
        "camera_embed.0": "class_embedding.linear_1",
        "camera_embed.2": "class_embedding.linear_2",
        "input_blocks.0.0": "conv_in",
        "middle_block.0": "mid_block.resnets.0",
        "middle_block.1": "mid_block.attentions.0",
        "middle_block.2": "mid_block.resnets.1",
        "out.0": "conv_norm_out",
        "out.2": "conv_out",
    }
    for level in range(levels):
        attention = "CrossAttn" in config.down_block_types[level]
        for layer in range(n):
            k = 1 + level * (n + 1) + layer
            pairs[f"input_blocks.{k}.0"] = f"down_blocks.{level}.resnets.{layer}"
            if attention:
                pairs[f"input_blocks.{k}.1"] = f"down_blocks.{level}.attentions.{layer}"
        if level < levels - 1:
            pairs[f"input_blocks.{(level + 1) * (n + 1)}.0.op"] = (
                f"down_blocks.{level}.downsamplers.0.conv"
            )
    for level in range(levels):
        attention = "CrossAttn" in config.up_block_types[level]
        for layer in range(n + 1):
            k = level * (n + 1) + layer
            pairs[f"output_blocks.{k}.0"] = f"up_blocks.{level}.resnets.{layer}"
            if attention:
                pairs[f"output_blocks.{k}.1"] = f"up_blocks.{level}.attentions.{layer}"
        if level < levels - 1:
            k = level * (n + 1) + n
            pairs[f"output_blocks.{k}.{2 if attention else 1}.conv"] = (
                f"up_blocks.{level}.upsamplers.0.conv"
            )
    return pairs


def convert_ldm_unet(state_dict: dict[str, Tensor], config) -> dict[str, Tensor]:
    """The ldm-layout UNet weights of ``state_dict`` (prefixed ``model.diffusion_model.`` or
    not; other keys ignored) under diffusers names for ``config``.

    Raises ModelNotAvailableError naming the first key that has no place.
    """
    prefixes = ldm_unet_prefixes(config)
    has_prefix = any(k.startswith(LDM_UNET_PREFIX) for k in state_dict)
    out: dict[str, Tensor] = {}
    for key, value in state_dict.items():
        if has_prefix:
            if not key.startswith(LDM_UNET_PREFIX):
                continue  # VAE, text encoder, schedule buffers
            key = key[len(LDM_UNET_PREFIX) :]
        parts = key.split(".")
        for depth in range(len(parts) - 1, 0, -1):
            head = ".".join(parts[:depth])
            if head in prefixes:
                target, rest = prefixes[head], ".".join(parts[depth:])
                break
        else:
            raise ModelNotAvailableError(
                f"MVDream checkpoint key {key!r} has no place in the UNet layout"
            )
        if ".resnets." in target:
            for old, new in _RESNET_RENAMES.items():
                if rest.startswith(old + "."):
                    rest = new + rest[len(old) :]
                    break
        out[f"{target}.{rest}"] = value
    return out


def ldm_unet_config(params: dict) -> dict:
    """The UNet2DConditionModel config of an ldm ``MultiViewUNetModel`` given by the
    ``unet_config.params`` of its yaml (MVDream's ``sd-v2-base.yaml`` gives SD 2.1 base's).

    Supported: ``use_spatial_transformer`` with ``num_head_channels`` (heads = channels /
    head channels) or ``num_heads``, ``legacy: false``, one transformer layer, GroupNorm(32),
    attention at the levels whose downsampling factor is in ``attention_resolutions``.
    """
    if params.get("legacy", False) or not params.get("use_spatial_transformer", True):
        raise ConfigError("only legacy: false ldm UNets with spatial transformers are supported")
    if params.get("transformer_depth", 1) != 1:
        raise ConfigError("only ldm UNets with transformer_depth 1 are supported")
    mc, mult = params["model_channels"], list(params["channel_mult"])
    channels = [mc * m for m in mult]
    attention = [2**level in params["attention_resolutions"] for level in range(len(mult))]
    head_channels = params.get("num_head_channels", -1)
    heads = [c // head_channels if head_channels > 0 else params["num_heads"] for c in channels]
    return {
        "_class_name": "UNet2DConditionModel",
        "sample_size": params["image_size"],
        "in_channels": params["in_channels"],
        "out_channels": params["out_channels"],
        "block_out_channels": channels,
        "layers_per_block": params["num_res_blocks"],
        "down_block_types": ["CrossAttnDownBlock2D" if a else "DownBlock2D" for a in attention],
        "up_block_types": ["CrossAttnUpBlock2D" if a else "UpBlock2D" for a in reversed(attention)],
        "cross_attention_dim": params["context_dim"],
        "attention_head_dim": heads,  # diffusers' UNet2D reads it as the number of heads
        "norm_num_groups": 32,
        "use_linear_projection": bool(params.get("use_linear_in_transformer", False)),
        "flip_sin_to_cos": True,
        "freq_shift": 0,
    }


def load_ldm_checkpoint(path) -> dict[str, Tensor]:
    """The state dict of a torch or safetensors checkpoint (memory-mapped when possible)."""
    if str(path).endswith(".safetensors"):
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except Exception as exc:
            raise ModelNotAvailableError(
                f"cannot read checkpoint {path}: {str(exc).splitlines()[0]}"
            ) from exc
    try:
        data = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except RuntimeError:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ModelNotAvailableError(
            f"cannot read checkpoint {path}: {str(exc).splitlines()[0]}"
        ) from exc
    return data.get("state_dict", data) if isinstance(data, dict) else data


def build_mvdream_unet(base_config, state_dict: dict[str, Tensor], camera_dim: int = 16):
    """A UNet2DConditionModel of ``base_config`` plus the camera embedding, holding the
    converted ldm weights of ``state_dict`` (every parameter filled, none left over)."""
    from diffusers import UNet2DConditionModel

    config = dict(base_config)
    config.update(class_embed_type="projection", projection_class_embeddings_input_dim=camera_dim)
    with torch.device("meta"):
        unet = UNet2DConditionModel.from_config(config)
    converted = convert_ldm_unet(state_dict, unet.config)
    expected = unet.state_dict()
    missing = sorted(set(expected) - set(converted))
    extra = sorted(set(converted) - set(expected))
    if missing or extra:
        what = f"lacks {missing[0]}" if missing else f"has unexpected {extra[0]}"
        raise ModelNotAvailableError(f"MVDream checkpoint does not fit the UNet: it {what}")
    for key, value in converted.items():
        if value.shape != expected[key].shape:
            if value.numel() != expected[key].numel():
                raise ModelNotAvailableError(
                    f"MVDream checkpoint {key}: shape {tuple(value.shape)}, UNet needs {tuple(expected[key].shape)}"
                )
            converted[key] = value.reshape(expected[key].shape)  # conv 1×1 ↔ linear projections
    unet.load_state_dict(converted, strict=True, assign=True)
    return unet


# ----------------------------------------------------------------------- the guidance
def _mvdream_distill() -> DistillationConfig:
    return DistillationConfig(
        guidance_scale=50.0,
        cfg=CFGConvention.FROM_UNCOND,
        shared_timestep=True,
        timesteps=TimestepSchedule(
            min_start=0.98,
            min_end=0.02,
            max_start=0.98,
            max_end=0.5,
            anneal_start=0.0,
            anneal_end=0.8,
        ),
    )


@dataclass
class MVDreamCameraConfig:
    """Cameras MVDream proposes: 4 views evenly spaced in azimuth around each object."""

    elevation_range: tuple[float, float] = (0.0, 30.0)
    """Elevation range (degrees), one draw per object."""
    fov_range: tuple[float, float] = (15.0, 60.0)
    """Vertical field of view range (degrees), one draw per object."""
    distance_range: tuple[float, float] = (0.8, 1.0)
    """Camera distance range, one draw per object (divided by tan(fov/2) if relative)."""
    relative_radius: bool = True
    """Scale the distance by 1/tan(fov/2), so the object fills the same share of the image."""
    render_resolution: int = param(256, ge=8)
    """Side of the square renders proposed from step ``low_resolution_steps`` on."""
    low_resolution: int = param(64, ge=8)
    """Side of the renders proposed before step ``low_resolution_steps`` (never above
    ``render_resolution``). MVDream-threestudio renders 64² until step 5000, then 256²."""
    low_resolution_steps: int = param(5000, ge=0)
    """Static steps (NeuS, then refinement, counted as one sequence) rendered at
    ``low_resolution`` first; 0: ``render_resolution`` from the start."""


@flat_loading_keys
@dataclass
class MVDreamConfig:
    """MVDream multi-view SDS."""

    model: str = DEFAULT_SD_MODEL
    """Stable Diffusion 2.1 base folder or hub id: VAE, text encoder, schedule, UNet config."""
    checkpoint: str | None = "MVDream/MVDream"
    """Hub id or local path of the ldm-layout checkpoint; None: the UNet of ``model``
    already is a MVDream UNet (diffusers layout with the camera embedding)."""
    checkpoint_file: str = "sd-v2.1-base-4view.pt"
    """Checkpoint file name inside the ``checkpoint`` repository or folder."""
    loading: ModelLoadingConfig = param(default_factory=ModelLoadingConfig)
    """Weight source, dtype, and kernel of the cross-attention layers (self-attention is
    always the multi-view SDPA)."""
    n_views: int = param(4, ge=1)
    """Views per object, contiguous in the batch."""
    resolution: int = param(256, ge=8)
    """Side of the images the model scores (MVDream was trained at 256)."""
    distill: DistillationConfig = param(default_factory=_mvdream_distill)
    """Scale 50 from the unconditional prediction, one t per batch, t annealed as MVDream's threestudio config."""
    recon_loss: bool = True
    """Use the x0-reconstruction loss (MVDream's default) instead of the plain SDS gradient."""
    recon_std_rescale: float = param(0.5, ge=0.0, le=1.0)
    """Blend of the x0 rescaled to the std of the unguided x0 (0: no rescaling)."""
    prompt: PromptConfig = param(default_factory=lambda: PromptConfig(view_dependent=False))
    """Negative prompt; view suffixes off (the camera embedding carries the view)."""
    vae: VaeEncodeConfig = param(default_factory=VaeEncodeConfig)
    """Chunking and memory options of the VAE encoding."""
    cameras: MVDreamCameraConfig = param(default_factory=MVDreamCameraConfig)
    """Cameras proposed to the stage."""
    seed: int | None = 0
    """Seed of the guidance's timestep, noise and camera draws; None: torch's global RNG."""


class MVDreamSDS(LatentScoreDistillation):
    """SDS (or x0 reconstruction) from MVDream on B = objects × n_views renders."""

    modality = "image"

    def __init__(self, components: DiffusionComponents, prompt: str, config: MVDreamConfig) -> None:
        super().__init__(components, config.distill, config.vae, config.precision, config.seed)
        if getattr(components.unet.config, "class_embed_type", None) != "projection":
            raise ConfigError(
                "MVDream needs a UNet with a camera embedding (class_embed_type='projection')"
            )
        self.config = config
        set_attention_backend(components.unet, config.attention)
        set_multiview_attention(components.unet, config.n_views)
        self.prompts = PromptEmbeddings.encode(
            prompt, config.prompt, components.tokenizer, components.text_encoder
        )
        components.text_encoder = None

    def on_device_change(self, device: torch.device) -> None:
        self.prompts = self.prompts.to(device)

    def propose_cameras(
        self, step: int, batch: int, generator: torch.Generator | None = None
    ) -> CameraProposal:
        """``batch`` cameras: batch / n_views objects, each seen from n_views evenly spaced
        azimuths, at ``low_resolution`` before step ``low_resolution_steps``."""
        v = self.config.n_views
        if batch % v:
            raise ConfigError(
                f"MVDream renders {v} views per object: the batch must be a multiple of {v}, got {batch}"
            )
        g = generator if generator is not None else self.generator
        c = self.config.cameras
        objects = batch // v
        side = c.render_resolution
        if step < c.low_resolution_steps:
            side = min(c.low_resolution, side)

        def draw(lo: float, hi: float, n: int) -> Tensor:
            return lo + (hi - lo) * torch.rand(n, generator=g)

        # elevation: half the time uniform in degrees, else uniform on the sphere
        lo, hi = c.elevation_range
        in_degrees = draw(lo, hi, objects)
        u = draw(0.0, 1.0, objects)
        s0, s1 = math.sin(math.radians(lo)), math.sin(math.radians(hi))
        on_sphere = torch.rad2deg(torch.asin(s0 + u * (s1 - s0)))
        elevation = torch.where(torch.rand(objects, generator=g) < 0.5, in_degrees, on_sphere)
        fov = draw(*c.fov_range, objects)
        distance = draw(*c.distance_range, objects)
        if c.relative_radius:
            distance = distance / torch.tan(torch.deg2rad(fov) / 2.0)
        azimuth = (torch.rand(objects, 1, generator=g) + torch.arange(v)) / v * 360.0 - 180.0
        cameras = Cameras.orbit(
            elevation.repeat_interleave(v),
            azimuth.reshape(-1),
            distance.repeat_interleave(v),
            fov.repeat_interleave(v),
            (side, side),
        )
        return CameraProposal(cameras, torch.arange(v).repeat(objects))

    def predictor(self, text: Tensor, uncond: Tensor, camera: Tensor):
        unet = self.components.unet
        context = torch.cat([text, uncond]).to(self.weight_dtype)
        labels = torch.cat([camera, camera]).to(self.weight_dtype)

        def predict(noisy: Tensor, t: Tensor) -> Tensor:
            return unet(
                noisy.to(self.weight_dtype), t, encoder_hidden_states=context, class_labels=labels
            ).sample

        return predict

    def __call__(self, inputs: GuidanceInput) -> GuidanceOutput:
        check_frames(inputs.frames, "MVDream")
        v = self.config.n_views
        if inputs.frames.shape[1] != 1 or inputs.frames.shape[0] % v:
            raise ConfigError(
                f"MVDream scores images in groups of {v} views: frames must be (k·{v},1,H,W,3), got {tuple(inputs.frames.shape)}"
            )
        self.ensure_device(inputs.frames.device)
        frames, elevation, azimuth = flatten_frames(inputs)
        images = resize_images(
            frames.permute(0, 3, 1, 2), (self.config.resolution, self.config.resolution)
        )
        latents = self.encode(images)
        text, uncond = self.prompts.select(elevation, azimuth, latents.shape[0])
        camera = mvdream_camera(inputs.cameras.c2w.to(latents.device, torch.float32))
        step = self.step(latents, self.predictor(text, uncond, camera), inputs.progress)
        if self.config.recon_loss:
            grad = latents.detach() - self.reconstruct_x0(step)
            grad = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
        else:
            grad = sds_gradient(step.eps, step.noise, step.weight, self.distill.grad_clip)
        loss = surrogate_loss(latents, grad)
        return GuidanceOutput(loss, step_logs(step, grad, loss_sds=loss.detach()))

    def reconstruct_x0(self, step) -> Tensor:
        """x̂0 of the guided ε̂, its std per object blended toward the unguided x̂0's (B,4,h,w)."""
        x0 = predict_x0(step.noisy, step.eps, step.alpha_bar)
        r = self.config.recon_std_rescale
        if r > 0:
            x0_text = predict_x0(step.noisy, step.eps_text, step.alpha_bar)
            v = self.config.n_views
            grouped = x0.reshape(-1, v, *x0.shape[1:])
            std = grouped.std(dim=(1, 2, 3, 4), keepdim=True)
            std_text = x0_text.reshape(grouped.shape).std(dim=(1, 2, 3, 4), keepdim=True)
            factor = (std_text + 1e-8) / (std + 1e-8)
            x0 = (r * grouped * factor + (1.0 - r) * grouped).reshape(x0.shape)
        return x0


def load_mvdream_components(
    config: MVDreamConfig, dtype: torch.dtype, device
) -> DiffusionComponents:
    """SD 2.1 base parts of ``config.model`` with the MVDream UNet of ``config.checkpoint``."""
    if config.checkpoint is None:
        return load_diffusion_components(config.model, dtype=dtype, device=device)
    # both are located before anything big is read, so a missing one fails at once
    ckpt_path = resolve_file(config.checkpoint, config.checkpoint_file)
    folder = resolve_folder(config.model)
    parts = load_diffusion_components(config.model, dtype=dtype, device=device, load_unet=False)
    from diffusers import UNet2DConditionModel

    base_config = copy.deepcopy(dict(UNet2DConditionModel.load_config(folder / "unet")))
    unet = build_mvdream_unet(base_config, load_ldm_checkpoint(ckpt_path))
    parts.unet = unet.to(device=device, dtype=dtype)
    parts.source = f"{config.checkpoint}/{config.checkpoint_file} + {config.model}"
    return parts
