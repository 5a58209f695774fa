"""Our MVDream UNet, loader and cameras against the original MVDream code (issue 21 §3).

tests/data/mvdream/ (README.md there) holds what github.com/bytedance/MVDream's own
classes produced: a tiny ldm-layout ``MultiViewUNetModel`` checkpoint with random weights,
its inputs and outputs for 2 objects × 4 views, the 16-vector camera input of 8 cameras, and
every key and shape of the full-size ``sd-v2.1-base-4view`` UNet. Everything goes through
the code the pipeline uses: ``build_guidance`` → ``load_mvdream_components`` →
``build_mvdream_unet`` → ``convert_ldm_unet``.

The fixture's outputs were computed on another machine: in float32 they agree with ours to
the reordering of fp32 sums by the instruction set and thread count (MKL, oneDNN), within
bounds set at ≥ 4× the largest error ``benchmarks/isa_spread.py`` measured (tables in the
tests' docstrings). Bit for bit holds only between two of our own runs in one process.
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
    MultiViewAttnProcessor,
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


#: max |ours − MVDream's| of the tiny UNet's ε (values of order 1), fp32 reordering only:
#: 6.1× the largest measured, 8.23e-6 (SDPA, AVX-512).
EPS_TOL = 5e-5
#: the same in float64 (the timestep sinusoid is float32 in both): 8.3× of 1.20e-14.
EPS64_TOL = 1e-13
#: a wrong variant misses the bound by at least this factor (smallest measured miss: 2600×).
MARGIN = 100.0
#: quantities with a bound of their own; every other one has its comparison's. The camera
#: ones: unit-length rows in float32 (ulp 6e-8; 1.19e-7 measured, 8.4×), matrices in float64
#: (2.2e-16 measured).
QUANTITY_BOUNDS = {
    "eps_float64": EPS64_TOL,
    "camera_vector": 1e-6,
    "camera_vector_float32": 1e-6,
    "cam2world_float64": 1e-12,
}

pytestmark = [pytest.mark.usefixtures("offline_one_thread"), pytest.mark.reference_fixture]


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


def max_abs(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max())


def attention_across_objects(unet) -> None:
    """Every multi-view self-attention folds all 8 views of the batch into one object."""
    for processor in unet.attn_processors.values():
        if isinstance(processor, MultiViewAttnProcessor):
            processor.num_views = 8


#: Deliberate regressions of the tiny UNet's inputs or wiring (in the test, not src/):
#: each object's cameras turned by +90° in azimuth (get_camera's 4 views are 90° apart,
#: so view k gets view k+1's camera), and self-attention across the 2 objects.
WRONG = ("azimuth_plus_90", "cross_object_attention")


def tiny_errors(tmp: Path, wrong: str | None = None) -> dict[str, float]:
    """max |ε − MVDream's ε| of the SDPA and math kernels in float32, SDPA in float64."""
    io = dict(load_file(DATA / "tiny-4view-io.safetensors"))
    if wrong == "azimuth_plus_90":
        io["camera"] = io["camera"].reshape(2, 4, 16).roll(-1, dims=1).reshape(8, 16)
    errors, unets = {}, {}
    for backend in (AttentionBackend.SDPA, AttentionBackend.MATH):
        unets[backend] = unet = tiny_unet(tmp / backend.value, backend)
        if wrong == "cross_object_attention":
            attention_across_objects(unet)
        errors[f"eps_{backend.value}"] = max_abs(run(unet, io), io["eps"])
    # SDPA: the math kernel takes q·kᵀ in float32 whatever the dtype, as ldm's does
    sdpa64 = run(unets[AttentionBackend.SDPA], io, torch.float64)
    errors["eps_float64"] = max_abs(sdpa64, io["eps_float64"])
    return errors


def bound(quantity: str, default: float = EPS_TOL) -> float:
    return QUANTITY_BOUNDS.get(quantity, default)


def test_tiny_checkpoint_output_equals_mvdream(tmp_path):
    """The tiny UNet's ε against MVDream's own, to fp32 reordering ≤ EPS_TOL = 5e-5 with either
    attention kernel (MVDream's own 2-thread runs differ from its 1-thread run by 4.2e-6);
    float64 to ≤ EPS64_TOL = 1e-13.

    isa_spread.py, 2026-12-24, AMD EPYC (AVX-512); cap/threads (uncapped: the same):
                default/1 default/2   avx2/1   avx2/2 avx512/1 avx512/2   bound
    eps_sdpa     6.6e-06  6.4e-06  5.9e-06  5.1e-06  8.2e-06  8.2e-06   5e-05
    eps_math     7.2e-06  6.7e-06  0.0e+00  4.2e-06  8.0e-06  7.5e-06   5e-05
    eps_float64  1.2e-14  1.2e-14  1.0e-14  1.0e-14  1.0e-14  1.0e-14   1e-13
    """
    errors = tiny_errors(tmp_path)
    over = {k: v for k, v in errors.items() if not v <= bound(k)}
    assert not over, over


@pytest.mark.parametrize("wrong", WRONG)
def test_tiny_checkpoint_wrong_variant_misses_the_bound(tmp_path, wrong):
    """Either wrong variant misses every ε bound by ≥ MARGIN = 100× (measured, AVX-512, 1
    thread: cameras +90° 0.158 = 3160× EPS_TOL, attention across objects 0.131 = 2620×)."""
    errors = tiny_errors(tmp_path, wrong)
    short = {k: v for k, v in errors.items() if not v >= MARGIN * bound(k)}
    assert not short, short


def test_tiny_checkpoint_mixes_the_four_views_of_one_object_only(tmp_path):
    """Moving view 1 of object 0 changes the other views of object 0 far beyond rounding and
    object 1 not at all: ours against ours in one process, bit for bit."""
    io = load_file(DATA / "tiny-4view-io.safetensors")
    unet = tiny_unet(tmp_path, AttentionBackend.MATH)
    moved = dict(io)
    moved["x"] = io["x"].clone()
    moved["x"][1] += torch.randn(io["x"][1].shape, generator=torch.Generator().manual_seed(0))
    still = run(unet, io)
    assert max_abs(still, io["eps"]) <= EPS_TOL
    change = (run(unet, moved) - still).abs().amax(dim=(1, 2, 3))
    assert (change[[0, 2, 3]] > MARGIN * EPS_TOL).all()  # the other views of object 0 see view 1
    assert torch.equal(change[4:], torch.zeros(4))  # object 1 does not
    attention_across_objects(unet)  # a wrong grouping lets object 1 see it too
    change = (run(unet, moved) - run(unet, io)).abs().amax(dim=(1, 2, 3))
    assert (change[4:] > MARGIN * EPS_TOL).all()


def camera_errors(tmp: Path | None = None, wrong: str | None = None) -> dict[str, float]:
    """cameras.json's 8 cameras against ours: max |difference| of the UNet's 16-vectors
    (float64 and float32 orbits) and of the float64 cam2world matrices."""
    data = json.loads((DATA / "cameras.json").read_text())["cameras"]
    elevation = torch.tensor([c["elevation_deg"] for c in data], dtype=torch.float64)
    azimuth = torch.tensor([c["azimuth_deg"] for c in data], dtype=torch.float64)
    distance = torch.tensor([c["distance"] for c in data], dtype=torch.float64)
    offset = 90.0 if wrong == "azimuth_plus_90" else 0.0  # the wrong variant: +90° off
    azimuth = azimuth + offset
    ours = Cameras.orbit(elevation, azimuth - 90.0, distance)
    expected = torch.tensor([c["unet_camera_vector"] for c in data])
    blender = torch.tensor([c["cam2world_blender"] for c in data], dtype=torch.float64)
    to_mvdream = torch.tensor(TO_MVDREAM_WORLD, dtype=torch.float64)
    # and in float32, as the guidance computes it
    ours32 = Cameras.orbit(elevation.float(), azimuth.float() - 90.0, distance.float())
    return {
        "camera_vector": max_abs(mvdream_camera(ours.c2w).float(), expected),
        "cam2world_float64": max_abs(to_mvdream @ ours.c2w, blender),
        "camera_vector_float32": max_abs(mvdream_camera(ours32.c2w), expected),
    }


def test_our_cameras_give_mvdreams_camera_vectors():
    """cameras.json's 8 cameras (MVDream's get_camera, elevation 15 and 30) are our orbit
    cameras at the same elevation, azimuth − 90° and distance: our azimuth 0 (+Z) is
    MVDream's azimuth 90 (+X of its +Y-up world), MVDream's azimuth 0 is our −90.
    float32 to ≤ 1e-6, float64 to ≤ 1e-12:

    isa_spread.py, 2026-12-24, AMD EPYC (AVX-512); cap/threads (uncapped: the same):
                          default/1 default/2   avx2/1   avx2/2 avx512/1 avx512/2   bound
    camera_vector          6.1e-17  6.1e-17  6.1e-17  6.1e-17  6.1e-17  6.1e-17   1e-06
    cam2world_float64      2.2e-16  2.2e-16  2.2e-16  2.2e-16  2.2e-16  2.2e-16   1e-12
    camera_vector_float32  1.2e-07  1.2e-07  8.7e-08  8.7e-08  8.7e-08  8.7e-08   1e-06
    """
    errors = camera_errors()
    over = {k: v for k, v in errors.items() if not v <= bound(k)}
    assert not over, over


def test_cameras_90_degrees_off_miss_every_camera_bound():
    errors = camera_errors(wrong="azimuth_plus_90")
    short = {k: v for k, v in errors.items() if not v >= MARGIN * bound(k, 1e-6)}
    assert not short, short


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


#: name → (measure(tmp, wrong) → {quantity: error}, the bound of quantities not in
#: QUANTITY_BOUNDS): what benchmarks/isa_spread.py runs.
MEASUREMENTS = {
    "mvdream-tiny-unet": (tiny_errors, EPS_TOL),
    "mvdream-cameras": (camera_errors, 1e-6),
}
