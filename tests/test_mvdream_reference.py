"""Our MVDream UNet, loader and cameras against the original MVDream code (issue 21 §3).

tests/data/mvdream/ (README.md there) holds what github.com/bytedance/MVDream's own
classes produced: a tiny ldm-layout ``MultiViewUNetModel`` checkpoint with random weights,
its inputs and outputs for 2 objects × 4 views, the 16-vector camera input of 8 cameras, and
every key and shape of the full-size ``sd-v2.1-base-4view`` UNet. Everything goes through
the code the pipeline uses: ``build_guidance`` → ``load_mvdream_components`` →
``build_mvdream_unet`` → ``convert_ldm_unet``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from textmesh4d.errors import ModelNotAvailableError
from textmesh4d.guidance.mvdream import (
    TO_MVDREAM_WORLD,
    MVDreamConfig,
    build_mvdream_unet,
    ldm_unet_config,
    mvdream_camera,
)
from textmesh4d.guidance.prompts import PromptConfig, View, view_indices
from textmesh4d.guidance.random_weights import CONFIG_ROOT
from textmesh4d.guidance.registry import build_guidance
from textmesh4d.guidance.score_distillation import AttentionBackend
from textmesh4d.render.camera import Cameras

DATA = Path(__file__).parent / "data" / "mvdream"
TINY_SD = Path(__file__).parent / "data" / "sds-reference" / "threestudio-sds" / "tiny-sd"
SCHEDULE_BUFFERS = (
    "betas",
    "alphas_cumprod",
    "alphas_cumprod_prev",
    "sqrt_alphas_cumprod",
    "sqrt_one_minus_alphas_cumprod",
    "log_one_minus_alphas_cumprod",
    "sqrt_recip_alphas_cumprod",
    "sqrt_recipm1_alphas_cumprod",
    "posterior_variance",
    "posterior_log_variance_clipped",
    "posterior_mean_coef1",
    "posterior_mean_coef2",
)


pytestmark = pytest.mark.usefixtures("offline_one_thread")


def tiny_unet(tmp_path: Path, attention: AttentionBackend):
    """The MVDream UNet our pipeline builds from the tiny checkpoint: a Stable Diffusion
    folder (the tiny SD's VAE, text encoder, schedule) whose UNet config is the tiny ldm
    config's, plus the ldm checkpoint file, loaded by build_guidance."""
    folder = tmp_path / "sd-base"
    shutil.copytree(TINY_SD, folder)
    (folder / "unet" / "diffusion_pytorch_model.safetensors").unlink()
    params = json.loads((DATA / "tiny-4view.json").read_text())["tiny_config"]
    (folder / "unet" / "config.json").write_text(json.dumps(ldm_unet_config(params)))
    config = MVDreamConfig(
        model=str(folder),
        checkpoint=str(DATA),
        checkpoint_file="tiny-4view.safetensors",
        attention=attention,
        n_views=json.loads((DATA / "tiny-4view.json").read_text())["num_frames"],
    )
    return build_guidance(config, "abc").components.unet


def run(unet, io, dtype=torch.float32):
    with torch.no_grad():
        return unet.to(dtype)(
            io["x"].to(dtype),
            io["timesteps"],
            encoder_hidden_states=io["context"].to(dtype),
            class_labels=io["camera"].to(dtype),
        ).sample


def test_tiny_checkpoint_output_equals_mvdream(tmp_path):
    io = load_file(DATA / "tiny-4view-io.safetensors")
    unet = tiny_unet(tmp_path, AttentionBackend.SDPA)
    # float64: the same function as MVDream's (float32 sinusoid in both) to rounding
    assert (run(unet, io, torch.float64) - io["eps_float64"]).abs().max() <= 1e-12
    # float32 with torch's SDPA kernels: 5.9e-6 here (MVDream's own 2-thread runs: 4.2e-6)
    assert (run(unet, io) - io["eps"]).abs().max() <= 1e-4


def test_tiny_checkpoint_is_bit_exact_with_the_math_attention(tmp_path):
    io = load_file(DATA / "tiny-4view-io.safetensors")
    unet = tiny_unet(tmp_path, AttentionBackend.MATH)
    assert torch.equal(run(unet, io), io["eps"])


def test_tiny_checkpoint_mixes_the_four_views_of_one_object_only(tmp_path):
    io = load_file(DATA / "tiny-4view-io.safetensors")
    unet = tiny_unet(tmp_path, AttentionBackend.MATH)
    moved = dict(io)
    moved["x"] = io["x"].clone()
    moved["x"][1] += torch.randn(io["x"][1].shape, generator=torch.Generator().manual_seed(0))
    change = (run(unet, moved) - io["eps"]).abs().amax(dim=(1, 2, 3))
    assert (change[[0, 2, 3]] > 1e-3).all()  # the other views of object 0 see view 1
    assert torch.equal(change[4:], torch.zeros(4))  # object 1 does not


def test_our_cameras_give_mvdreams_camera_vectors():
    """cameras.json's 8 cameras (MVDream's get_camera, elevation 15 and 30) are our orbit
    cameras at the same elevation, azimuth − 90° and distance: our azimuth 0 (+Z) is
    MVDream's azimuth 90 (+X of its +Y-up world), MVDream's azimuth 0 is our −90."""
    data = json.loads((DATA / "cameras.json").read_text())["cameras"]
    elevation = torch.tensor([c["elevation_deg"] for c in data], dtype=torch.float64)
    azimuth = torch.tensor([c["azimuth_deg"] for c in data], dtype=torch.float64)
    distance = torch.tensor([c["distance"] for c in data], dtype=torch.float64)
    ours = Cameras.orbit(elevation, azimuth - 90.0, distance)
    expected = torch.tensor([c["unet_camera_vector"] for c in data])
    assert (mvdream_camera(ours.c2w).float() - expected).abs().max() <= 1e-6
    blender = torch.tensor([c["cam2world_blender"] for c in data], dtype=torch.float64)
    to_mvdream = torch.tensor(TO_MVDREAM_WORLD, dtype=torch.float64)
    assert (to_mvdream @ ours.c2w - blender).abs().max() <= 1e-12
    # and in float32, as the guidance computes it
    ours32 = Cameras.orbit(elevation.float(), azimuth.float() - 90.0, distance.float())
    assert (mvdream_camera(ours32.c2w) - expected).abs().max() <= 1e-6


def test_sd_and_mvdream_agree_on_the_front():
    """Stable Diffusion's view suffix of a camera is the one MVDream-threestudio's prompts
    give the camera MVDream receives (threestudio's azimuth is atan2(y, x) of the camera
    position in that z-up world; front within 45° of 0, back within 45° of 180)."""
    azimuth = torch.arange(-178.0, 180.0, 2.0)  # 0 included, none on a ±45° or ±135° boundary
    cameras = Cameras.orbit(torch.full_like(azimuth, 20.0), azimuth, 2.0)
    ours = view_indices(cameras.elevation_deg, cameras.azimuth_deg, PromptConfig())
    position = mvdream_camera(cameras.c2w).reshape(-1, 4, 4)[:, :3, 3]
    threestudio_azimuth = torch.rad2deg(torch.atan2(position[:, 1], position[:, 0]))
    theirs = view_indices(torch.full_like(azimuth, 20.0), threestudio_azimuth, PromptConfig())
    assert torch.equal(ours, theirs)
    assert ours[azimuth == 0.0].item() == list(View).index(View.FRONT)
    # our front camera is the azimuth-90 camera of MVDream's get_camera (cameras.json)
    front = json.loads((DATA / "cameras.json").read_text())["cameras"][1]
    assert front["azimuth_deg"] == 90.0 and front["elevation_deg"] == 15
    ours_front = mvdream_camera(Cameras.orbit(15.0, 0.0, 1.0).c2w)[0]
    assert (ours_front - torch.tensor(front["unet_camera_vector"])).abs().max() <= 1e-6


def full_size_state_dict() -> dict[str, torch.Tensor]:
    """Meta tensors with the keys and shapes of the published checkpoint's UNet, plus VAE,
    text-encoder and schedule keys as the whole LatentDiffusionInterface holds them."""
    state = {}
    for line in (DATA / "sd-v2.1-base-4view-unet-keys.tsv").read_text().splitlines():
        key, shape, _dtype = line.split("\t")
        state[key] = torch.empty([int(n) for n in shape.split(",")], device="meta")
    state["first_stage_model.encoder.conv_in.weight"] = torch.empty(128, 3, 3, 3, device="meta")
    state["first_stage_model.quant_conv.bias"] = torch.empty(8, device="meta")
    state["cond_stage_model.model.ln_final.weight"] = torch.empty(1024, device="meta")
    state["cond_stage_model.model.positional_embedding"] = torch.empty(77, 1024, device="meta")
    for name in SCHEDULE_BUFFERS:
        state[name] = torch.empty(1000, device="meta")
    return state


def sd21_base_unet_config() -> dict:
    return json.loads((CONFIG_ROOT / "sd21-base" / "unet" / "config.json").read_text())


def test_full_size_checkpoint_fills_every_parameter_and_nothing_else():
    state = full_size_state_dict()
    unet = build_mvdream_unet(sd21_base_unet_config(), state)
    params = dict(unet.named_parameters())
    assert len(params) == 690 and len(unet.state_dict()) == 690
    assert sum(p.numel() for p in params.values()) == 867_572_164
    assert all(p.is_meta for p in params.values())  # nothing was allocated
    assert params["class_embedding.linear_1.weight"].shape == (1280, 16)


def test_full_size_checkpoint_with_a_key_missing_or_extra_is_refused():
    state = full_size_state_dict()
    del state["model.diffusion_model.output_blocks.5.2.conv.weight"]
    with pytest.raises(ModelNotAvailableError, match="lacks up_blocks.1.upsamplers.0.conv"):
        build_mvdream_unet(sd21_base_unet_config(), state)
    state = full_size_state_dict()
    state["model.diffusion_model.middle_block.3.weight"] = torch.empty(1, device="meta")
    with pytest.raises(ModelNotAvailableError, match="middle_block.3.weight"):
        build_mvdream_unet(sd21_base_unet_config(), state)


def test_mvdreams_ldm_config_is_sd21_bases_unet_at_256_pixels():
    params = json.loads((DATA / "tiny-4view.json").read_text())[
        "sd-v2-base.yaml unet_config.params"
    ]
    ours = ldm_unet_config(params)
    base = sd21_base_unet_config()
    assert {k: v for k, v in ours.items() if base.get(k) != v} == {"sample_size": 32}
