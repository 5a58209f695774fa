"""The FLOP counter (textmesh4d.flops): one UNet call against an analytic count from its
config, the published sizes against the figures counted when the count was planned, and the
floor arithmetic."""

from __future__ import annotations

import pytest
import torch

from textmesh4d.flops import (
    GPUS,
    LiveBytes,
    floor_seconds,
    meta_modules,
    unet_call,
    vae_encode,
)

TINY_UNET = {
    "block_out_channels": (32, 64),
    "down_block_types": ("CrossAttnDownBlock2D", "DownBlock2D"),
    "up_block_types": ("UpBlock2D", "CrossAttnUpBlock2D"),
    "layers_per_block": 1,
    "cross_attention_dim": 24,
    "attention_head_dim": (4, 8),
    "norm_num_groups": 8,
    "in_channels": 4,
    "out_channels": 4,
    "sample_size": 8,
    "use_linear_projection": True,
}


def analytic_unet_flops(config: dict, batch: int, side: int, tokens: int) -> int:
    """2 FLOPs per multiply-add of every convolution, linear layer and attention product of
    a diffusers UNet2DConditionModel (SD layout: resnets, transformer blocks with self- and
    cross-attention and a GEGLU feed-forward, stride-2 downsamplers, nearest upsamplers),
    from its config alone."""
    ch = list(config["block_out_channels"])
    layers, ctx = config["layers_per_block"], config["cross_attention_dim"]
    temb = 4 * ch[0]

    def conv(cin, cout, k, s):  # s: output side
        return 2 * batch * s * s * cin * cout * k * k

    def linear(rows, cin, cout):
        return 2 * rows * cin * cout

    def resnet(cin, cout, s):
        f = conv(cin, cout, 3, s) + conv(cout, cout, 3, s) + linear(batch, temb, cout)
        return f + (conv(cin, cout, 1, s) if cin != cout else 0)

    def transformer(c, s):
        n = s * s
        rows = batch * n
        f = 2 * linear(rows, c, c)  # proj_in, proj_out
        f += 4 * linear(rows, c, c)  # self-attention q, k, v, out
        f += 2 * (2 * batch * n * n * c)  # QKᵀ and AV over all heads
        f += 2 * linear(rows, c, c)  # cross-attention q, out
        f += 2 * linear(batch * tokens, ctx, c)  # cross-attention k, v
        f += 2 * (2 * batch * n * tokens * c)
        f += linear(rows, c, 8 * c) + linear(rows, 4 * c, c)  # GEGLU feed-forward
        return f

    total = linear(batch, ch[0], temb) + linear(batch, temb, temb)  # time embedding
    total += conv(config["in_channels"], ch[0], 3, side)
    skips = [ch[0]]
    s, cin = side, ch[0]
    for i, kind in enumerate(config["down_block_types"]):
        for _ in range(layers):
            total += resnet(cin, ch[i], s)
            cin = ch[i]
            total += transformer(cin, s) if kind.startswith("CrossAttn") else 0
            skips.append(cin)
        if i < len(ch) - 1:
            s //= 2
            total += conv(cin, cin, 3, s)
            skips.append(cin)
    total += 2 * resnet(cin, cin, s) + transformer(cin, s)  # the mid block
    rev = ch[::-1]
    for i, kind in enumerate(config["up_block_types"]):
        for _ in range(layers + 1):
            total += resnet(cin + skips.pop(), rev[i], s)
            cin = rev[i]
            total += transformer(cin, s) if kind.startswith("CrossAttn") else 0
        if i < len(ch) - 1:
            s *= 2
            total += conv(cin, cin, 3, s)
    return total + conv(ch[0], config["out_channels"], 3, side)


def test_tiny_unet_count_equals_the_analytic_count():
    from diffusers import UNet2DConditionModel

    with torch.device("meta"):
        unet = UNet2DConditionModel(**TINY_UNET).eval()
    flops, _ = unet_call(unet, (3, 4, 8, 8), context_dim=24)
    # the UNet's context has 77 tokens (unet_call)
    assert flops == analytic_unet_flops(TINY_UNET, 3, 8, 77)


def test_full_sd_unet_count_equals_the_analytic_count_of_its_config():
    from textmesh4d.guidance.random_weights import SD21_BASE_CONFIGS, read_config

    config = read_config(SD21_BASE_CONFIGS / "unet" / "config.json")
    flops, _ = unet_call(meta_modules("sd")["unet"], (8, 4, 32, 32))
    assert flops == analytic_unet_flops(config, 8, 32, 77)


@pytest.mark.parametrize(
    "what, tflop",
    [
        ("sd unet 64", 6.43),
        ("sd unet 32", 1.45),
        ("vae 512", 1.12),
        ("vae 256", 0.27),
        ("vae 320x576", 0.78),
        ("unet3d", 42.7),
    ],
)
def test_full_size_counts_agree_with_the_planned_table(what, tflop):
    """The figures of the issue that planned the count (one call each, forward), to 5 %."""
    sd, video = meta_modules("sd"), None
    if what == "sd unet 64":
        flops = unet_call(sd["unet"], (8, 4, 64, 64))[0]
    elif what == "sd unet 32":
        flops = unet_call(sd["unet"], (8, 4, 32, 32))[0]
    elif what.startswith("vae"):
        h, w = {"vae 512": (512, 512), "vae 256": (256, 256), "vae 320x576": (320, 576)}[what]
        flops = vae_encode(sd["vae"], h, w).forward
    else:
        video = meta_modules("video")
        flops = unet_call(video["unet"], (4, 4, 12, 40, 72))[0]
    assert flops / 1e12 == pytest.approx(tflop, rel=0.05)


def test_encoder_backward_to_the_input_costs_about_one_forward():
    """Frozen weights: the backward is the input gradient only (convolutions: one transposed
    product each), not the 2× of training."""
    enc = vae_encode(meta_modules("sd")["vae"], 256, 256)
    assert 0.9 < enc.backward / enc.forward < 1.1


def test_live_bytes_counts_what_is_alive_at_once():
    x = torch.zeros(1000, 1000, device="meta")
    memory = LiveBytes()
    with memory:
        for _ in range(5):
            y = x * 2  # the previous y is freed when rebound: at most two alive
        del y
    assert memory.peak == 2 * 4 * 10**6
    assert memory.live == 0


@pytest.mark.parametrize(
    "name, card",
    [
        ("NVIDIA H100 80GB HBM3", "H100 SXM"),
        ("NVIDIA A100-SXM4-80GB", "A100 SXM 80GB"),
        ("NVIDIA GeForce RTX 4090", "RTX 4090"),
        ("NVIDIA RTX A5000", "RTX A5000"),
        ("NVIDIA H200", "H200 SXM"),
        ("Tesla T4", None),
    ],
)
def test_cards_are_found_by_their_cuda_name(name, card):
    from textmesh4d.flops import gpu_peak

    found = gpu_peak(name)
    assert (found.name if found else None) == card


def test_floor_is_flops_over_peak():
    h100 = next(g for g in GPUS if g.name.startswith("H100"))
    assert floor_seconds(989.4e12 * 60, h100) == pytest.approx(60.0)
    assert floor_seconds(989.4e12 * 60, h100, 0.4) == pytest.approx(150.0)


def test_phase_counts_follow_the_levers():
    """On cpu-tiny's priors: keeping the activations drops exactly the recompute entries,
    and SD on half the views halves SD's encodes and UNet batch."""
    from textmesh4d.flops_phases import phase_counts
    from textmesh4d.pipeline import resolve_config

    cfg = resolve_config("cpu-tiny", prompt="a panda")
    for prior in (cfg.priors.mvdream, cfg.priors.sds, cfg.priors.video):
        prior.vae.checkpoint = prior.vae.checkpoint_auto = True
    checkpointed, kept = phase_counts(cfg), phase_counts(cfg, activations_fit=True)
    for a, b in zip(checkpointed, kept):
        recompute = sum(c.flops for c in a.components if "VAE recompute" in c.name)
        assert recompute > 0
        assert a.step_flops - b.step_flops == pytest.approx(recompute, rel=1e-12)
    cfg.priors.sds.views_per_step = 2
    half = {c.name: c.flops for c in phase_counts(cfg, activations_fit=True)[0].components}
    full = {c.name: c.flops for c in kept[0].components}
    views = cfg.static.views.views
    assert half["SD VAE encode ×2"] == pytest.approx(full[f"SD VAE encode ×{views}"] * 2 / views)
    assert "SD UNet, batch 4, 8×8" in half and f"SD UNet, batch {2 * views}, 8×8" in full


def test_the_generate_estimate_is_the_count_over_the_peak():
    from textmesh4d.doctor import DeviceInfo, estimate_line, run_estimate
    from textmesh4d.flops_phases import phase_counts, run_flops
    from textmesh4d.pipeline import resolve_config

    cfg = resolve_config("cpu-tiny", prompt="a panda")
    device = DeviceInfo("posed", "cuda", 2**34, 2**34, 100.0, "posed")
    flops, peak, plausible = run_estimate(cfg, device)
    assert flops == run_flops(phase_counts(cfg))
    assert peak == pytest.approx(flops / 100e12) and plausible == pytest.approx(peak / 0.4)
    assert estimate_line(cfg, device).startswith(f"estimate: {flops / 1e15:.3g} PFLOP")


def test_a_dynamic_step_counts_its_window_not_the_whole_clip():
    """A step renders, solves and scores W frames: L = 48 at W = 12 costs one L = 12 step."""
    from textmesh4d.doctor import DeviceInfo, run_estimate
    from textmesh4d.flops_phases import dynamic_phase_count, phase_counts, run_flops
    from textmesh4d.pipeline import resolve_config

    def step(frames: int, window: int | None) -> float:
        cfg = resolve_config("paper", prompt="a panda", frames=frames)
        cfg.dynamic.window = window
        return dynamic_phase_count(cfg).step_flops

    assert step(48, 12) == step(12, 12) == step(12, None)  # None: min(native 24, L)
    assert step(48, None) == step(24, 24) < step(48, 0)  # 0: all L frames at once
    # a run from a mesh is its dynamic phase: the estimate counts nothing else
    cfg = resolve_config("cpu-tiny", prompt="a panda")
    cfg.from_mesh = "mesh.obj"
    device = DeviceInfo("posed", "cuda", 2**34, 2**34, 100.0, "posed")
    (dynamic,) = [p for p in phase_counts(cfg) if p.phase == "dynamic"]
    assert run_estimate(cfg, device)[0] == run_flops([dynamic]) > 0
