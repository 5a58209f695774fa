"""Our guidance classes against the public implementations' own gradients (issue 27).

tests/data/sds-reference/ holds what threestudio's ``StableDiffusionGuidance``, 4D-fy's
``ZeroscopeGuidance`` and MVDream-threestudio's ``MultiviewDiffusionGuidance`` computed on
tiny random models (README.md there: code, commits, formulas, quirks). Each test builds OUR
guidance from the fixture's model folder with :func:`build_guidance` (a local folder goes
through the same resolver and loaders as a hub id, offline), feeds the stored text
embeddings, forces the stored t, ε and VAE posterior noise through the guidance's
``draw_*`` methods (the documented test seam of ``LatentScoreDistillation``), and compares
the gradient with respect to the latents, and to the RGB renders where stored.

The references were computed on another machine. With the same operations in the same
order, what is left is fp32 reordering: MKL's matrix products and oneDNN's convolutions
sum in an order that depends on the instruction set (SSE4.1, AVX2, AVX-512) and the thread
count. Every comparison is ‖ours − reference‖ / ‖reference‖ ≤ a bound set at ≥ 4× the
largest error measured over ``ATEN_CPU_CAPABILITY`` × MKL/oneDNN caps × 1 and 2 threads by
``benchmarks/isa_spread.py`` (tables in each test's docstring; "default" is torch's
SSE path with oneDNN at SSE4.1 and MKL at SSE4.2). On the AMD CPU measured, MKL gives the
same sgemm bits under its AVX2 and AVX512 caps (it takes them on Intel CPUs only), so
Intel's AVX-512 MKL kernels are not in the tables; the bounds' ≥ 5× headroom on the
gradients is for them.

The ``test_wrong_*`` tests show that the bounds still catch a real regression: a missing
w(t) or a halved guidance scale misses every bound by ≥ MARGIN = 100× (≥ 242× measured). A
camera 90° off and self-attention across objects are caught by the MVDream tests (see
``test_wrong_mvdream_variant_misses_the_bounds``; test_mvdream_reference.py's 4-view
fixture misses its ε bound under either by ≥ 2600×).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
import yaml
from safetensors.torch import load_file

from textmesh4d.guidance.base import GuidanceInput
from textmesh4d.guidance.mvdream import (
    TO_MVDREAM_WORLD,
    MultiViewAttnProcessor,
    MVDreamConfig,
    ldm_unet_config,
    mvdream_camera,
)
from textmesh4d.guidance.prompts import PromptConfig, PromptEmbeddings
from textmesh4d.guidance.registry import build_guidance
from textmesh4d.guidance.score_distillation import AttentionBackend, Weighting
from textmesh4d.guidance.sds import SDSConfig
from textmesh4d.guidance.video import VideoSDSConfig
from textmesh4d.render.camera import Cameras

DATA = Path(__file__).parent / "data" / "sds-reference"

#: ‖ours − reference‖/‖reference‖ (and |ratio − 1| of losses and norms) against a fixture:
#: fp32 reordering only; 7.1× the largest measured, 7.05e-5 (4D-fy's dloss/drgb).
TOL = 5e-4
#: our ᾱ table against the reference's, max relative: 1 ulp measured (1.19e-7), 8.4×.
TABLE_TOL = 1e-6
#: ldm's ᾱ (float64, then float32) against diffusers' float32 one, max absolute: 4.77e-7
#: under every ISA and thread count (a formula difference, not reordering), 4.2×.
LDM_TABLE_TOL = 2e-6
#: our MVDream camera 16-vectors against the fixture's, max absolute: exactly 0 measured.
CAMERA_TOL = 1e-6
#: a batch of 4 videos against each alone through the same UNet3D, ×101 by CFG: 5.0× the
#: largest measured, 5.98e-5.
BATCH_TOL = 3e-4
#: the math attention kernel against SDPA, both ours: 9.1× the largest measured, 1.10e-6.
MATH_SDPA_TOL = 1e-5
#: a wrong variant misses every bound by at least this factor (the smallest measured miss:
#: 348×, 4D-fy's latent gradient without w(t)).
MARGIN = 100.0
#: quantities with a bound of their own; every other one has its comparison's.
QUANTITY_BOUNDS = {
    "alphas_cumprod": TABLE_TOL,
    "alphas_cumprod_vs_ldm": LDM_TABLE_TOL,
    "camera_input": CAMERA_TOL,
    "alone_vs_fixture": TOL,
}

pytestmark = [pytest.mark.usefixtures("offline_one_thread"), pytest.mark.reference_fixture]


def rel(ours: torch.Tensor, ref: torch.Tensor) -> float:
    """‖ours − ref‖ / ‖ref‖ in float64."""
    ours, ref = ours.detach().double(), ref.detach().double()
    return float((ours - ref).norm() / ref.norm())


def ratio_error(ours: float, ref: float) -> float:
    return abs(float(ours) / float(ref) - 1)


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


def use_stored_table(guidance, io: dict) -> float:
    """Our loader's ᾱ table against the scheduler's the reference used: max relative error
    (the scheduler's fp32 β → ᾱ products round by the ISA in the last bit). The guidance then
    gets the stored table and the stored text embeddings, so the comparisons below measure
    the UNet and VAE alone."""
    ours, ref = guidance.components.alphas_cumprod.double(), io["alphas_cumprod"].double()
    error = float(((ours - ref).abs() / ref).max())
    guidance.components.alphas_cumprod = io["alphas_cumprod"]
    guidance.prompts = stored_prompts(io)
    return error


def start_from_latents(guidance, latents: torch.Tensor) -> None:
    """The reference's latent-input runs: our VAE encoding replaced by the given latents
    (returned per image, as our ``encode`` returns them)."""
    guidance.encode = lambda images: latents


# ----------------------------------------------------------------------- wrong variants
#: Deliberate regressions, each a change of the built guidance's distillation settings
#: (nothing in src/ changes): the SDS weight w(t) = 1 − ᾱ_t dropped (w = 1), the guidance
#: scale halved (the fixtures' 100 → 50).
SDS_WRONG: dict[str, dict] = {
    "no_weight": {"weighting": Weighting.UNIFORM},
    "half_guidance_scale": {"guidance_scale": 50.0},
}


def make_wrong(guidance, **changes) -> None:
    guidance.distill = dataclasses.replace(guidance.distill, **changes)


#: MVDream's x0 reconstruction uses no w(t); its wrong variants are the guidance scale
#: halved, the cameras turned by +90° in azimuth, and self-attention over all 8 views of
#: the 2 objects instead of each object's 4.
MVDREAM_WRONG = ("half_guidance_scale", "azimuth_plus_90", "cross_object_attention")


def attention_across_objects(unet) -> None:
    """Every multi-view self-attention folds all the views of the batch (8) into one object."""
    for processor in unet.attn_processors.values():
        if isinstance(processor, MultiViewAttnProcessor):
            processor.num_views = 8


# ----------------------------------------------------------------------- threestudio SDS
def _threestudio(wrong: str | None = None, **overrides):
    config = SDSConfig(model=str(DATA / "threestudio-sds" / "tiny-sd"), **overrides)
    guidance = build_guidance(config, "abc")
    make_wrong(guidance, **SDS_WRONG.get(wrong, {}))
    io = load_file(DATA / "threestudio-sds" / "io.safetensors")
    return guidance, io, use_stored_table(guidance, io)


def threestudio_latent_errors(tmp: Path, wrong: str | None = None) -> dict[str, float]:
    guidance, io, table = _threestudio(wrong)
    # threestudio's rgb_as_latents path: (B,64,64,4) permuted, so channels_last at the UNet
    latents = io["latent/latents"].contiguous(memory_format=torch.channels_last)
    latents.requires_grad_(True)
    start_from_latents(guidance, latents)
    force(guidance, io["latent/t"], io["latent/noise"])
    frames = torch.zeros(2, 1, 8, 8, 3)
    out = guidance(GuidanceInput(frames, Cameras.orbit(0.0, 0.0, 2.0), 0, 1))
    (grad,) = torch.autograd.grad(out.loss, latents)
    return {
        "alphas_cumprod": table,
        "dloss_dlatents": rel(grad, io["latent/dloss_dlatents"]),
        "grad": rel(grad * 2, io["latent/grad"]),  # d loss / d x = grad / B
        "loss": ratio_error(out.loss.detach(), io["latent/loss_sds"]),
        "grad_norm": ratio_error(out.logs["grad_norm"], io["latent/grad_norm"]),
    }


def threestudio_rgb_errors(tmp: Path, wrong: str | None = None) -> dict[str, float]:
    guidance, io, table = _threestudio(wrong, resolution=512)
    seen = force(guidance, io["rgb/t"], io["rgb/noise"], io["rgb/vae_posterior_noise"])
    frames = io["rgb/rgb"][:, None].clone().requires_grad_(True)  # (1,1,64,64,3)
    out = guidance(GuidanceInput(frames, Cameras.orbit(0.0, 0.0, 2.0), 0, 1))
    (grad,) = torch.autograd.grad(out.loss, frames)
    return {
        "alphas_cumprod": table,
        "encoded_latents": rel(seen["latents"], io["rgb/latents"]),
        "dloss_drgb": rel(grad[:, 0], io["rgb/dloss_drgb"]),
        "loss": ratio_error(out.loss.detach(), io["rgb/loss_sds"]),
    }


def test_threestudio_sds_latent_gradient(tmp_path):
    """threestudio's latent-input SDS step, to fp32 reordering ≤ TOL = 5e-4 (ᾱ: TABLE_TOL).

    isa_spread.py, 2026-12-24, AMD EPYC (AVX-512); cap/threads (uncapped: the same):
                   default/1 default/2   avx2/1   avx2/2 avx512/1 avx512/2   bound
    alphas_cumprod  1.2e-07  1.2e-07  0.0e+00  0.0e+00  0.0e+00  0.0e+00   1e-06
    dloss_dlatents  4.0e-05  4.1e-05  0.0e+00  3.4e-05  4.4e-05  4.4e-05   5e-04
    grad            4.0e-05  4.1e-05  3.1e-08  3.4e-05  4.4e-05  4.4e-05   5e-04
    loss            1.9e-06  1.5e-06  0.0e+00  2.0e-06  2.7e-06  3.1e-06   5e-04
    grad_norm       9.1e-07  7.1e-07  0.0e+00  1.0e-06  1.4e-06  1.5e-06   5e-04
    """
    assert_within(threestudio_latent_errors(tmp_path), TOL)


def test_threestudio_sds_rgb_gradient(tmp_path):
    """threestudio's RGB-input SDS step through the VAE, to fp32 reordering ≤ TOL = 5e-4.

    isa_spread.py, 2026-12-24, AMD EPYC (AVX-512); cap/threads (uncapped: the same):
                    default/1 default/2   avx2/1   avx2/2 avx512/1 avx512/2   bound
    alphas_cumprod   1.2e-07  1.2e-07  0.0e+00  0.0e+00  0.0e+00  0.0e+00   1e-06
    encoded_latents  2.6e-07  5.5e-06  0.0e+00  5.5e-06  3.6e-08  5.5e-06   5e-04
    dloss_drgb       4.0e-05  5.9e-05  0.0e+00  5.9e-05  4.3e-05  6.4e-05   5e-04
    loss             3.0e-06  3.2e-06  0.0e+00  1.6e-06  0.0e+00  8.4e-07   5e-04
    """
    assert_within(threestudio_rgb_errors(tmp_path), TOL)


# ----------------------------------------------------------------------- 4D-fy video SDS
def _fourdfy(wrong: str | None = None):
    config = VideoSDSConfig(model=str(DATA / "4dfy-video-sds" / "tiny-zeroscope"))
    guidance = build_guidance(config, "abc")
    make_wrong(guidance, **SDS_WRONG.get(wrong, {}))
    io = load_file(DATA / "4dfy-video-sds" / "io.safetensors")
    return guidance, io, use_stored_table(guidance, io)


def fourdfy_latent_errors(tmp: Path, wrong: str | None = None) -> dict[str, float]:
    guidance, io, table = _fourdfy(wrong)
    latents = io["latent/latents"].clone().requires_grad_(True)  # (1,4,F,16,16)
    # our encode returns (B·F,4,h,w) per frame; VideoSDS stacks them back to (B,4,F,h,w)
    start_from_latents(guidance, latents[0].transpose(0, 1))
    seen = force(guidance, io["latent/t"], io["latent/noise"])
    frames = torch.zeros(1, 4, 8, 8, 3)
    out = guidance(GuidanceInput(frames, Cameras.orbit(0.0, 0.0, 2.0), 0, 1))
    assert seen["latents"].is_contiguous()  # as 4D-fy's latent run at the UNet
    (grad,) = torch.autograd.grad(out.loss, latents)
    return {
        "alphas_cumprod": table,
        "grad": rel(grad, io["latent/grad"]),  # B = 1 video: d loss / d x = grad
        "loss": ratio_error(out.loss.detach(), io["latent/loss_sds_video"]),
    }


def fourdfy_rgb_errors(tmp: Path, wrong: str | None = None) -> dict[str, float]:
    # 4D-fy encodes the frames of a video in one VAE call, we one at a time
    guidance, io, table = _fourdfy(wrong)
    posterior = io["rgb/vae_posterior_noise"]  # (F,4,40,72): frame f from rgb/rgb[f]
    seen = force(guidance, io["rgb/t"], io["rgb/noise"], posterior)
    frames = io["rgb/rgb"][None].clone().requires_grad_(True)  # (1,F,20,36,3)
    out = guidance(GuidanceInput(frames, Cameras.orbit(0.0, 0.0, 2.0), 0, 1))
    (grad,) = torch.autograd.grad(out.loss, frames)
    return {
        "alphas_cumprod": table,
        "encoded_latents": rel(seen["latents"], io["rgb/latents"]),
        "dloss_drgb": rel(grad[0], io["rgb/dloss_drgb"]),
        "loss": ratio_error(out.loss.detach(), io["rgb/loss_sds_video"]),
    }


def test_fourdfy_video_sds_latent_gradient(tmp_path):
    """4D-fy's latent-input video SDS step, to fp32 reordering ≤ TOL = 5e-4.

    isa_spread.py, 2026-12-24, AMD EPYC (AVX-512); cap/threads (uncapped: the same):
                   default/1 default/2   avx2/1   avx2/2 avx512/1 avx512/2   bound
    alphas_cumprod  1.2e-07  1.2e-07  0.0e+00  0.0e+00  0.0e+00  0.0e+00   1e-06
    grad            6.1e-05  6.1e-05  3.6e-08  6.1e-05  6.7e-05  6.6e-05   5e-04
    loss            4.9e-06  8.5e-07  0.0e+00  1.1e-06  2.8e-06  7.7e-07   5e-04
    """
    assert_within(fourdfy_latent_errors(tmp_path), TOL)


def test_fourdfy_video_sds_rgb_gradient(tmp_path):
    """4D-fy's RGB-input video SDS step through the VAE, to fp32 reordering ≤ TOL = 5e-4.

    isa_spread.py, 2026-12-24, AMD EPYC (AVX-512); cap/threads (uncapped: the same):
                    default/1 default/2   avx2/1   avx2/2 avx512/1 avx512/2   bound
    alphas_cumprod   1.2e-07  1.2e-07  0.0e+00  0.0e+00  0.0e+00  0.0e+00   1e-06
    encoded_latents  3.0e-07  4.0e-06  0.0e+00  4.0e-06  3.7e-08  4.0e-06   5e-04
    dloss_drgb       5.9e-05  6.8e-05  0.0e+00  7.1e-05  6.1e-05  7.0e-05   5e-04
    loss             5.8e-07  3.9e-07  0.0e+00  3.9e-07  9.6e-08  2.1e-06   5e-04
    """
    assert_within(fourdfy_rgb_errors(tmp_path), TOL)


def _fourdfy_batch() -> tuple[dict[str, float], torch.Tensor, torch.Tensor, dict]:
    """A batch of 4 videos against each alone; video 0 alone against the fixture."""
    guidance, io, _table = _fourdfy()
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
    errors = {}
    for b in range(4):
        alone = grad_of(latents[b : b + 1], t[b : b + 1], noise[b : b + 1])
        if b == 0:
            errors["alone_vs_fixture"] = rel(alone, io["latent/grad"])
        errors[f"batched_vs_alone[{b}]"] = rel(batched[b : b + 1], alone)
    return errors, batched, t, io


def fourdfy_batch_errors(tmp: Path, wrong: str | None = None) -> dict[str, float]:
    return _fourdfy_batch()[0]


def test_fourdfy_weight_broadcast_differs_from_ours_only_for_several_videos(tmp_path):
    """4D-fy's ``(1 − ᾱ[t]).view(-1,1,1,1)`` against (B,4,F,h,w) latents lines the B weights
    up with the channel axis; ours weights each video by its own t, so a batch of videos
    gets what 4D-fy gives each video on its own (the B = 1 tests above), to the rounding of
    a batch of 4 through the UNet3D (≤ BATCH_TOL, ×101 by the guidance scale), where a wrong
    weight would be ≥ 10 %.

    isa_spread.py, 2026-12-24, AMD EPYC (AVX-512); cap/threads (uncapped: the same):
                        default/1 default/2   avx2/1   avx2/2 avx512/1 avx512/2   bound
    alone_vs_fixture     6.1e-05  6.1e-05  3.6e-08  6.1e-05  6.7e-05  6.6e-05   5e-04
    batched_vs_alone[0]  4.9e-05  5.0e-05  5.2e-05  4.5e-05  4.5e-05  4.6e-05   3e-04
    batched_vs_alone[1]  5.3e-05  5.4e-05  4.8e-05  4.8e-05  4.7e-05  4.6e-05   3e-04
    batched_vs_alone[2]  5.0e-05  5.2e-05  4.4e-05  4.9e-05  4.7e-05  4.4e-05   3e-04
    batched_vs_alone[3]  6.0e-05  4.9e-05  4.3e-05  5.1e-05  4.6e-05  5.0e-05   3e-04
    """
    errors, batched, t, io = _fourdfy_batch()
    assert_within(errors, BATCH_TOL)
    w = 1.0 - io["alphas_cumprod"][t]
    residual = batched / w.view(-1, 1, 1, 1, 1)  # ε̂ − ε
    fourdfy = w.view(-1, 1, 1, 1) * residual  # 4D-fy's l.296 with B = 4 = channels
    expected = residual * w.view(1, -1, 1, 1, 1)  # channel c of every video weighted by w[c]
    assert torch.allclose(fourdfy, expected, rtol=1e-6, atol=0)
    assert rel(fourdfy, batched) > MARGIN * BATCH_TOL
    with pytest.raises(RuntimeError):  # any other number of videos does not broadcast
        w[:2].view(-1, 1, 1, 1) * residual[:2]


# ----------------------------------------------------------------------- MVDream-threestudio
def sd_folder_for(unet_params: dict, root: Path) -> Path:
    """A Stable Diffusion folder for MVDream's VAE/text encoder/schedule (the tiny SD ones;
    the latent-input run uses none of their weights) with a UNet config of ``unet_params``."""
    folder = root / "sd-base"
    if folder.exists():
        return folder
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
    ours, stored = guidance.components.alphas_cumprod.double(), io["alphas_cumprod"].double()
    table = float((ours - stored).abs().max())
    guidance.components.alphas_cumprod = io["alphas_cumprod"]
    guidance.prompts = stored_prompts(io)
    return guidance, io, table


MVDREAM_ELEVATION = [15.0] * 4 + [30.0] * 4
#: MVDream's azimuths of the 8 fixture cameras; ours are these − 90° (our 0 is its 90).
MVDREAM_AZIMUTH = [0.0, 90, 180, 270, 45, 135, 225, 315]


def mvdream_fixture_cameras(io: dict, azimuth_offset: float = 0.0) -> Cameras:
    """The fixture's cameras as ours: its c2w (MVDream-threestudio's z-up world) rotated back
    into our y-up world, exactly (a permutation). They are the orbit cameras at MVDream's
    elevation and azimuth − 90° (our azimuth 0 is MVDream's 90), distance 2.5. A nonzero
    ``azimuth_offset`` (degrees) gives those orbit cameras turned by it instead."""
    azimuth = torch.tensor(MVDREAM_AZIMUTH) - 90.0 + azimuth_offset
    orbit = Cameras.orbit(torch.tensor(MVDREAM_ELEVATION), azimuth, 2.5, 40.0, (16, 16))
    if azimuth_offset:
        return orbit
    c2w = torch.tensor(TO_MVDREAM_WORLD).T @ io["c2w"]
    assert (c2w - orbit.c2w).abs().max() <= 1e-6
    return dataclasses.replace(orbit, c2w=c2w)


def mvdream_errors(tmp: Path, rescale: float, wrong: str | None = None) -> dict[str, float]:
    guidance, io, table = _mvdream(tmp, recon_std_rescale=rescale)
    if wrong == "half_guidance_scale":  # the fixture's 50 → 25
        make_wrong(guidance, guidance_scale=guidance.distill.guidance_scale / 2)
    if wrong == "cross_object_attention":
        attention_across_objects(guidance.components.unet)
    cameras = mvdream_fixture_cameras(io, 90.0 if wrong == "azimuth_plus_90" else 0.0)
    camera = float((mvdream_camera(cameras.c2w) - io["latent/camera"]).abs().max())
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
    (grad,) = torch.autograd.grad(out.loss, latents)
    if rescale:
        target = io["latent/dloss_dlatents"]
    else:  # the target is x̂0 itself
        target = (io["latent/latents"] - io["latent/x0_recon"]) / 8
    return {
        "alphas_cumprod_vs_ldm": table,
        "camera_input": camera,
        "loss": ratio_error(out.loss.detach(), io[f"{key}/loss_sds"]),
        "grad_norm": ratio_error(out.logs["grad_norm"] / 8, io[f"{key}/grad_norm"]),
        "dloss_dlatents": rel(grad, target),
    }


@pytest.mark.parametrize("rescale", [0.5, 0.0])
def test_mvdream_threestudio_x0_reconstruction_gradient(tmp_path, rescale):
    """MVDream-threestudio's x0-reconstruction step, to fp32 reordering ≤ TOL = 5e-4.

    rescale 0.5, then rescale 0 —
    isa_spread.py, 2026-12-24, AMD EPYC (AVX-512); cap/threads (uncapped: the same):
                          default/1 default/2   avx2/1   avx2/2 avx512/1 avx512/2   bound
    alphas_cumprod_vs_ldm  4.8e-07  4.8e-07  4.8e-07  4.8e-07  4.8e-07  4.8e-07   2e-06
    camera_input           0.0e+00  0.0e+00  0.0e+00  0.0e+00  0.0e+00  0.0e+00   1e-06
    loss                   6.0e-08  6.0e-08  1.8e-07  1.8e-07  4.2e-07  4.2e-07   5e-04
    grad_norm              6.0e-08  6.0e-08  6.0e-08  6.0e-08  1.8e-07  1.8e-07   5e-04
    dloss_dlatents         2.7e-05  2.7e-05  1.2e-07  1.2e-07  2.9e-05  2.9e-05   5e-04
    isa_spread.py, 2026-12-24, AMD EPYC (AVX-512); cap/threads (uncapped: the same):
                          default/1 default/2   avx2/1   avx2/2 avx512/1 avx512/2   bound
    alphas_cumprod_vs_ldm  4.8e-07  4.8e-07  4.8e-07  4.8e-07  4.8e-07  4.8e-07   2e-06
    camera_input           0.0e+00  0.0e+00  0.0e+00  0.0e+00  0.0e+00  0.0e+00   1e-06
    loss                   4.4e-07  4.4e-07  8.8e-08  8.8e-08  6.1e-07  6.1e-07   5e-04
    grad_norm              1.0e-07  1.0e-07  1.0e-07  1.0e-07  3.1e-07  3.1e-07   5e-04
    dloss_dlatents         2.7e-05  2.7e-05  8.2e-08  8.2e-08  2.9e-05  2.9e-05   5e-04
    """
    assert_within(mvdream_errors(tmp_path, rescale), TOL)


# ----------------------------------------------------------------------- ours against ours
def math_sdpa_errors(tmp: Path, wrong: str | None = None) -> dict[str, float]:
    errors = {}
    for target in ("threestudio-sds/tiny-sd", "4dfy-video-sds/tiny-zeroscope"):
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
        errors[target.split("/")[0]] = rel(b, a)
    return errors


def test_math_attention_matches_sdpa(tmp_path):
    """The ``math`` kernel is the same attention as SDPA, rounded in ldm's order: both ours,
    in one process, they differ by rounding only (≤ MATH_SDPA_TOL = 1e-5).

    isa_spread.py, 2026-12-24, AMD EPYC (AVX-512); cap/threads (uncapped: the same):
                    default/1 default/2   avx2/1   avx2/2 avx512/1 avx512/2   bound
    threestudio-sds  7.5e-07  7.6e-07  7.7e-07  6.9e-07  6.0e-07  6.2e-07   1e-05
    4dfy-video-sds   1.1e-06  1.1e-06  1.1e-06  9.8e-07  8.9e-07  1.1e-06   1e-05
    """
    errors = math_sdpa_errors(tmp_path)
    assert all(e > 0 for e in errors.values())  # two kernels, not one
    assert_within(errors, MATH_SDPA_TOL)


# ----------------------------------------------------------------------- regressions are caught
def assert_within(errors: dict[str, float], bound: float) -> None:
    """Each error within its bound: ``QUANTITY_BOUNDS``' or else ``bound``."""
    over = {
        k: (v, QUANTITY_BOUNDS.get(k, bound))
        for k, v in errors.items()
        if not v <= QUANTITY_BOUNDS.get(k, bound)
    }
    assert not over, f"over the bound (error, bound): {over}"


def assert_all_missed(
    errors: dict[str, float],
    bound: float,
    skip=("alphas_cumprod", "alphas_cumprod_vs_ldm", "camera_input", "encoded_latents"),
) -> None:
    """Each of the guidance's outputs misses ``bound`` by ≥ MARGIN× (the ᾱ table, the camera
    input and the VAE encoding in ``skip`` are inputs of the guidance step, not outputs)."""
    caught = {k: v for k, v in errors.items() if k not in skip}
    short = {k: v for k, v in caught.items() if not v >= MARGIN * bound}
    assert caught and not short, f"a wrong variant within {MARGIN:g}× of {bound:.1e}: {short}"


SDS_MEASURES: dict[str, Callable] = {
    "threestudio-latent": threestudio_latent_errors,
    "threestudio-rgb": threestudio_rgb_errors,
    "4dfy-latent": fourdfy_latent_errors,
    "4dfy-rgb": fourdfy_rgb_errors,
}


@pytest.mark.parametrize("wrong", sorted(SDS_WRONG))
@pytest.mark.parametrize("measure", sorted(SDS_MEASURES))
def test_wrong_sds_variant_misses_every_bound(tmp_path, measure, wrong):
    """Each wrong variant misses every bound of the gradients, losses and norms by
    ≥ MARGIN = 100×. Smallest miss over the quantities, measured (2026-12-24, AMD EPYC,
    AVX-512, 1 thread), in units of TOL:

    ====================  =========  ===================
    comparison            no w(t)    guidance scale / 2
    ====================  =========  ===================
    threestudio-latent    890×       646×
    threestudio-rgb       764×       804×
    4dfy-latent           348×       502×
    4dfy-rgb              4140×      580×
    ====================  =========  ===================
    """
    assert_all_missed(SDS_MEASURES[measure](tmp_path, wrong), TOL)


@pytest.mark.parametrize("rescale", [0.5, 0.0])
def test_wrong_mvdream_variant_misses_the_bounds(tmp_path, rescale):
    """A halved guidance scale misses every bound of the x0 test by ≥ MARGIN× (measured
    ≥ 240×). This fixture's tiny UNet hardly responds to its embeddings (t = 700 → 100 or
    the cameras of the next view change ε by 5e-7 relative), so a camera 90° off shows in
    the camera input it is given (≥ MARGIN × CAMERA_TOL; the 4-view fixture of
    test_mvdream_reference.py catches it in ε by 3000×), and its self-attention mixes the
    views weakly, so attention across the 2 objects moves the gradient by 10.5× TOL
    (asserted ≥ 5×; the 4-view fixture: 2600×)."""
    assert_all_missed(mvdream_errors(tmp_path, rescale, "half_guidance_scale"), TOL)
    errors = mvdream_errors(tmp_path, rescale, "azimuth_plus_90")
    assert errors["camera_input"] >= MARGIN * CAMERA_TOL
    errors = mvdream_errors(tmp_path, rescale, "cross_object_attention")
    assert errors["dloss_dlatents"] >= 5 * TOL


#: name → (measure(tmp, wrong) → {quantity: error}, the bound of quantities not in
#: QUANTITY_BOUNDS): what benchmarks/isa_spread.py runs.
MEASUREMENTS: dict[str, tuple[Callable, float]] = {
    **{name: (fn, TOL) for name, fn in SDS_MEASURES.items()},
    "4dfy-batch": (fourdfy_batch_errors, BATCH_TOL),
    "mvdream-x0[rescale=0.5]": (lambda tmp, wrong=None: mvdream_errors(tmp, 0.5, wrong), TOL),
    "mvdream-x0[rescale=0]": (lambda tmp, wrong=None: mvdream_errors(tmp, 0.0, wrong), TOL),
    "math-vs-sdpa": (math_sdpa_errors, MATH_SDPA_TOL),
}
