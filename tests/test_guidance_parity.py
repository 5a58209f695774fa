"""Our guidance classes against the public implementations' own gradients (issue 27).

tests/data/sds-reference/ holds what threestudio's ``StableDiffusionGuidance``, 4D-fy's
``ZeroscopeGuidance`` and MVDream-threestudio's ``MultiviewDiffusionGuidance`` computed on
tiny random models (README.md there: code, commits, formulas, quirks). Each test builds OUR
guidance from the fixture's model folder with :func:`build_guidance` (a local folder goes
through the same resolver and loaders as a hub id, offline), feeds the stored text
embeddings, forces the stored t, ε and VAE posterior noise through the guidance's
``draw_*`` methods (the documented test seam of ``LatentScoreDistillation``), and compares
the gradient with respect to the latents, and to the RGB renders where stored.

Bit-exactness needs one thread, frozen weights, the reference's memory layout at the UNet
and its ᾱ table (README.md, "Bit-exact reproduction"); every comparison below is
‖ours − reference‖ / ‖reference‖ ≤ 1e-5.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch
import yaml
from safetensors.torch import load_file

from textmesh4d.guidance.base import GuidanceInput
from textmesh4d.guidance.mvdream import (
    TO_MVDREAM_WORLD,
    MVDreamConfig,
    ldm_unet_config,
    mvdream_camera,
)
from textmesh4d.guidance.prompts import PromptConfig, PromptEmbeddings
from textmesh4d.guidance.registry import build_guidance
from textmesh4d.guidance.score_distillation import AttentionBackend
from textmesh4d.guidance.sds import SDSConfig
from textmesh4d.guidance.video import VideoSDSConfig
from textmesh4d.render.camera import Cameras

DATA = Path(__file__).parent / "data" / "sds-reference"
TOL = 1e-5


pytestmark = pytest.mark.usefixtures("offline_one_thread")


def rel(ours: torch.Tensor, ref: torch.Tensor) -> float:
    """‖ours − ref‖ / ‖ref‖ in float64."""
    ours, ref = ours.detach().double(), ref.detach().double()
    return float((ours - ref).norm() / ref.norm())


def force(guidance, t: torch.Tensor, noise: torch.Tensor, posterior=None) -> dict:
    """Make ``guidance`` use the stored t, ε (and VAE posterior ε); returns what it saw."""
    seen: dict = {}

    def draw_timesteps_and_noise(latents, progress):
        seen["latents"] = latents
        assert noise.shape == latents.shape
        # the reference's ε has its latents' memory layout (randn_like)
        return t.expand(latents.shape[0]), noise.to(memory_format=_layout(latents))

    def draw_posterior_noise(mean):
        assert posterior is not None and posterior.shape == mean.shape
        return posterior

    guidance.draw_timesteps_and_noise = draw_timesteps_and_noise
    guidance.draw_posterior_noise = draw_posterior_noise
    return seen


def _layout(x: torch.Tensor) -> torch.memory_format:
    if x.ndim == 4 and x.is_contiguous(memory_format=torch.channels_last):
        return torch.channels_last
    if x.ndim == 5 and x.is_contiguous(memory_format=torch.channels_last_3d):
        return torch.channels_last_3d
    return torch.contiguous_format


def stored_prompts(io: dict) -> PromptEmbeddings:
    return PromptEmbeddings(
        io["text_embeddings_cond"],
        None,
        io["text_embeddings_uncond"],
        PromptConfig(view_dependent=False),
    )


def start_from_latents(guidance, latents: torch.Tensor) -> None:
    """The reference's latent-input runs: our VAE encoding replaced by the given latents
    (returned per image, as our ``encode`` returns them)."""
    guidance.encode = lambda images: latents


# ----------------------------------------------------------------------- threestudio SDS
def _threestudio(**overrides):
    config = SDSConfig(model=str(DATA / "threestudio-sds" / "tiny-sd"), **overrides)
    guidance = build_guidance(config, "abc")
    io = load_file(DATA / "threestudio-sds" / "io.safetensors")
    # our loader's ᾱ is the scheduler's table the reference used
    assert torch.equal(guidance.components.alphas_cumprod, io["alphas_cumprod"])
    guidance.prompts = stored_prompts(io)
    return guidance, io


def test_threestudio_sds_latent_gradient():
    guidance, io = _threestudio()
    # threestudio's rgb_as_latents path: (B,64,64,4) permuted, so channels_last at the UNet
    latents = io["latent/latents"].contiguous(memory_format=torch.channels_last)
    latents.requires_grad_(True)
    start_from_latents(guidance, latents)
    force(guidance, io["latent/t"], io["latent/noise"])
    frames = torch.zeros(2, 1, 8, 8, 3)
    out = guidance(GuidanceInput(frames, Cameras.orbit(0.0, 0.0, 2.0), 0, 1))
    (grad,) = torch.autograd.grad(out.loss, latents)
    assert rel(grad, io["latent/dloss_dlatents"]) <= TOL
    assert rel(grad * 2, io["latent/grad"]) <= TOL  # d loss / d x = grad / B
    assert abs(float(out.loss.detach()) / float(io["latent/loss_sds"]) - 1) <= TOL
    assert abs(out.logs["grad_norm"] / float(io["latent/grad_norm"]) - 1) <= TOL


def test_threestudio_sds_rgb_gradient():
    guidance, io = _threestudio(resolution=512)
    seen = force(guidance, io["rgb/t"], io["rgb/noise"], io["rgb/vae_posterior_noise"])
    frames = io["rgb/rgb"][:, None].clone().requires_grad_(True)  # (1,1,64,64,3)
    out = guidance(GuidanceInput(frames, Cameras.orbit(0.0, 0.0, 2.0), 0, 1))
    assert rel(seen["latents"], io["rgb/latents"]) <= TOL
    (grad,) = torch.autograd.grad(out.loss, frames)
    assert rel(grad[:, 0], io["rgb/dloss_drgb"]) <= TOL
    assert abs(float(out.loss.detach()) / float(io["rgb/loss_sds"]) - 1) <= TOL


# ----------------------------------------------------------------------- 4D-fy video SDS
def _fourdfy(**overrides):
    config = VideoSDSConfig(model=str(DATA / "4dfy-video-sds" / "tiny-zeroscope"), **overrides)
    guidance = build_guidance(config, "abc")
    io = load_file(DATA / "4dfy-video-sds" / "io.safetensors")
    assert torch.equal(guidance.components.alphas_cumprod, io["alphas_cumprod"])
    guidance.prompts = stored_prompts(io)
    return guidance, io


def test_fourdfy_video_sds_latent_gradient():
    guidance, io = _fourdfy()
    latents = io["latent/latents"].clone().requires_grad_(True)  # (1,4,F,16,16)
    # our encode returns (B·F,4,h,w) per frame; VideoSDS stacks them back to (B,4,F,h,w)
    start_from_latents(guidance, latents[0].transpose(0, 1))
    seen = force(guidance, io["latent/t"], io["latent/noise"])
    frames = torch.zeros(1, 4, 8, 8, 3)
    out = guidance(GuidanceInput(frames, Cameras.orbit(0.0, 0.0, 2.0), 0, 1))
    assert seen["latents"].is_contiguous()  # as 4D-fy's latent run at the UNet
    (grad,) = torch.autograd.grad(out.loss, latents)
    assert rel(grad, io["latent/grad"]) <= TOL  # B = 1 video: d loss / d x = grad
    assert abs(float(out.loss.detach()) / float(io["latent/loss_sds_video"]) - 1) <= TOL


def test_fourdfy_video_sds_rgb_gradient():
    # 4D-fy encodes the frames of a video in one VAE call, we one at a time: same bits here
    guidance, io = _fourdfy()
    posterior = io["rgb/vae_posterior_noise"]  # (F,4,40,72): frame f from rgb/rgb[f]
    seen = force(guidance, io["rgb/t"], io["rgb/noise"], posterior)
    frames = io["rgb/rgb"][None].clone().requires_grad_(True)  # (1,F,20,36,3)
    out = guidance(GuidanceInput(frames, Cameras.orbit(0.0, 0.0, 2.0), 0, 1))
    assert rel(seen["latents"], io["rgb/latents"]) <= TOL
    (grad,) = torch.autograd.grad(out.loss, frames)
    assert rel(grad[0], io["rgb/dloss_drgb"]) <= TOL
    assert abs(float(out.loss.detach()) / float(io["rgb/loss_sds_video"]) - 1) <= TOL


def test_fourdfy_weight_broadcast_differs_from_ours_only_for_several_videos():
    """4D-fy's ``(1 − ᾱ[t]).view(-1,1,1,1)`` against (B,4,F,h,w) latents lines the B weights
    up with the channel axis; ours weights each video by its own t, so a batch of videos
    gets exactly what 4D-fy gives each video on its own (the B = 1 tests above)."""
    guidance, io = _fourdfy()
    ref = io["latent/latents"]
    g = torch.Generator().manual_seed(3)
    latents = torch.cat([ref, ref + 0.1 * torch.randn(3, *ref.shape[1:], generator=g)])
    noise = torch.cat([io["latent/noise"], torch.randn(3, *ref.shape[1:], generator=g)])
    t = torch.tensor([613, 100, 400, 900])
    frames = torch.zeros(1, 4, 8, 8, 3)

    def grad_of(x, t_, eps):
        x = x.clone().requires_grad_(True)
        start_from_latents(
            guidance, x.permute(0, 2, 1, 3, 4).reshape(-1, *x.shape[1:2], *x.shape[3:])
        )
        force(guidance, t_, eps)
        out = guidance(
            GuidanceInput(
                frames.expand(len(x), -1, -1, -1, -1), Cameras.orbit(0.0, [0.0] * len(x), 2.0), 0, 1
            )
        )
        return torch.autograd.grad(out.loss, x)[0] * len(x)  # w·(ε̂ − ε) per video

    batched = grad_of(latents, t, noise)
    for b in range(4):
        alone = grad_of(latents[b : b + 1], t[b : b + 1], noise[b : b + 1])
        if b == 0:
            assert rel(alone, io["latent/grad"]) <= TOL
        # a batch of 4 through the UNet3D rounds ε differently in the last bits (~5e-7),
        # ×101 by the guidance scale: 5e-5 here, where a wrong weight would be ≥ 10 %
        assert rel(batched[b : b + 1], alone) <= 2e-4

    w = 1.0 - io["alphas_cumprod"][t]
    residual = batched / w.view(-1, 1, 1, 1, 1)  # ε̂ − ε
    fourdfy = w.view(-1, 1, 1, 1) * residual  # 4D-fy's l.296 with B = 4 = channels
    expected = residual * w.view(1, -1, 1, 1, 1)  # channel c of every video weighted by w[c]
    assert torch.allclose(fourdfy, expected, rtol=1e-6, atol=0)
    assert rel(fourdfy, batched) > 0.1
    with pytest.raises(RuntimeError):  # any other number of videos does not broadcast
        w[:2].view(-1, 1, 1, 1) * residual[:2]


# ----------------------------------------------------------------------- MVDream-threestudio
def sd_folder_for(unet_params: dict, root: Path) -> Path:
    """A Stable Diffusion folder for MVDream's VAE/text encoder/schedule (the tiny SD ones;
    the latent-input run uses none of their weights) with a UNet config of ``unet_params``."""
    folder = root / "sd-base"
    shutil.copytree(DATA / "threestudio-sds" / "tiny-sd", folder)
    (folder / "unet" / "diffusion_pytorch_model.safetensors").unlink()
    config = ldm_unet_config(unet_params)
    (folder / "unet" / "config.json").write_text(json.dumps(config))
    return folder


def _mvdream(tmp_path, **overrides):
    ref = DATA / "mvdream-threestudio"
    params = yaml.safe_load((ref / "tiny-mvdream" / "config.yaml").read_text())
    config = MVDreamConfig(
        model=str(sd_folder_for(params["model"]["params"]["unet_config"]["params"], tmp_path)),
        checkpoint=str(ref / "tiny-mvdream"),
        checkpoint_file="unet.safetensors",
        attention=AttentionBackend.MATH,  # MVDream's own attention numerics (no xformers)
        **overrides,
    )
    guidance = build_guidance(config, "abc")
    io = load_file(ref / "io.safetensors")
    # ldm's table (float64, then float32) differs from diffusers' float32 one by ≤ 4.8e-7
    assert torch.allclose(guidance.components.alphas_cumprod, io["alphas_cumprod"], atol=1e-6)
    guidance.components.alphas_cumprod = io["alphas_cumprod"]
    guidance.prompts = stored_prompts(io)
    return guidance, io


def mvdream_fixture_cameras(io: dict) -> Cameras:
    """The fixture's cameras as ours: its c2w (MVDream-threestudio's z-up world) rotated back
    into our y-up world, exactly (a permutation). They are the orbit cameras at MVDream's
    elevation and azimuth − 90° (our azimuth 0 is MVDream's 90), distance 2.5."""
    elevation = torch.tensor([15.0] * 4 + [30.0] * 4)
    azimuth = torch.tensor([0.0, 90, 180, 270, 45, 135, 225, 315]) - 90.0
    orbit = Cameras.orbit(elevation, azimuth, 2.5, 40.0, (16, 16))
    c2w = torch.tensor(TO_MVDREAM_WORLD).T @ io["c2w"]
    assert (c2w - orbit.c2w).abs().max() <= 1e-6
    return dataclasses.replace(orbit, c2w=c2w)


@pytest.mark.parametrize("rescale", [0.5, 0.0])
def test_mvdream_threestudio_x0_reconstruction_gradient(tmp_path, rescale):
    guidance, io = _mvdream(tmp_path, recon_std_rescale=rescale)
    cameras = mvdream_fixture_cameras(io)
    assert torch.equal(mvdream_camera(cameras.c2w), io["latent/camera"])
    latents = io["latent/latents"].clone().requires_grad_(True)  # (8,4,16,16), 2 objects
    # as MVDream-threestudio: one t for the whole batch, 980 at the start of the anneal
    t, _ = guidance.draw_timesteps_and_noise(latents, 0.0)
    assert torch.equal(t, torch.full((8,), 980))
    assert len(set(guidance.draw_timesteps_and_noise(latents, 0.9)[0].tolist())) == 1
    start_from_latents(guidance, latents)
    force(guidance, io["latent/t"], io["latent/noise"])  # one t for all 8 views
    frames = torch.zeros(8, 1, 16, 16, 3)
    out = guidance(GuidanceInput(frames, cameras, 0, 1))
    key = "latent" if rescale else "latent[rescale0]"
    assert abs(float(out.loss.detach()) / float(io[f"{key}/loss_sds"]) - 1) <= TOL
    assert abs(out.logs["grad_norm"] / float(io[f"{key}/grad_norm"]) / 8 - 1) <= TOL
    (grad,) = torch.autograd.grad(out.loss, latents)
    if rescale:
        assert rel(grad, io["latent/dloss_dlatents"]) <= TOL
    else:  # the target is x̂0 itself
        assert rel(grad, (io["latent/latents"] - io["latent/x0_recon"]) / 8) <= TOL


@pytest.mark.parametrize("target", ["threestudio-sds/tiny-sd", "4dfy-video-sds/tiny-zeroscope"])
def test_math_attention_matches_sdpa(target):
    """The ``math`` kernel is the same attention as SDPA, rounded in ldm's order."""
    config = (VideoSDSConfig if "zeroscope" in target else SDSConfig)(model=str(DATA / target))
    unets = {}
    for backend in (AttentionBackend.SDPA, AttentionBackend.MATH):
        config.attention = backend
        unets[backend] = build_guidance(config, "abc").components.unet
    processors = unets[AttentionBackend.MATH].attn_processors.values()
    assert {type(p).__name__ for p in processors} == {"MathAttnProcessor"}
    g = torch.Generator().manual_seed(0)
    shape = (2, 4, 3, 8, 8) if "zeroscope" in target else (2, 4, 8, 8)
    x, context = torch.randn(shape, generator=g), torch.randn(2, 77, 32, generator=g)
    with torch.no_grad():
        a, b = (
            u(x, torch.tensor([10, 900]), encoder_hidden_states=context).sample
            for u in unets.values()
        )
    assert 0 < rel(b, a) <= 1e-5  # 1e-6 measured
