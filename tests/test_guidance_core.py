"""Known answers of the score-distillation core (no diffusion model needed)."""

from __future__ import annotations

import math

import pytest
import torch

from textmesh4d.errors import ConfigError
from textmesh4d.guidance.score_distillation import (
    CFGConvention,
    Precision,
    TimestepSchedule,
    VaeEncodeConfig,
    Weighting,
    combine_cfg,
    encode_images,
    noise_latents,
    predict_x0,
    resolve_dtype,
    sample_timesteps,
    sds_gradient,
    sds_weights,
    surrogate_loss,
    to_epsilon,
)
from textmesh4d.guidance.tiny import tiny_vae


def test_cfg_conventions():
    text, uncond = torch.tensor([3.0]), torch.tensor([1.0])
    # threestudio SDS: text + s (text - uncond) = 3 + 2*2
    assert combine_cfg(text, uncond, 2.0, CFGConvention.FROM_TEXT).item() == 7.0
    # diffusers / MVDream / VSD: uncond + s (text - uncond) = 1 + 2*2
    assert combine_cfg(text, uncond, 2.0, CFGConvention.FROM_UNCOND).item() == 5.0
    # scale 1 from the unconditional prediction is the text prediction
    assert combine_cfg(text, uncond, 1.0, CFGConvention.FROM_UNCOND).item() == 3.0


def test_timestep_schedule_anneals_linearly_between_its_fractions():
    s = TimestepSchedule(
        min_start=0.98, min_end=0.02, max_start=0.98, max_end=0.5, anneal_start=0.2, anneal_end=0.6
    )
    assert s.bounds(0.0) == pytest.approx((0.98, 0.98))
    assert s.bounds(0.2) == pytest.approx((0.98, 0.98))
    assert s.bounds(0.4) == pytest.approx((0.5, 0.74))  # halfway: (0.98+0.02)/2, (0.98+0.5)/2
    assert s.bounds(0.6) == pytest.approx((0.02, 0.5))
    assert s.bounds(1.0) == pytest.approx((0.02, 0.5))
    assert s.integer_range(1.0, 1000) == (20, 500)


def test_timestep_schedule_step_change_and_sampling_range():
    s = TimestepSchedule(max_start=0.98, max_end=0.5, anneal_start=0.5, anneal_end=0.5)
    assert s.integer_range(0.49, 1000) == (20, 980)
    assert s.integer_range(0.5, 1000) == (20, 980)  # the jump comes right after anneal_start
    assert s.integer_range(0.51, 1000) == (20, 500)
    g = torch.Generator().manual_seed(0)
    t = sample_timesteps(s, 0.75, 4000, 1000, generator=g)
    assert int(t.min()) == 20 and int(t.max()) == 500  # inclusive bounds are reached
    shared = sample_timesteps(s, 0.0, 8, 1000, shared=True, generator=g)
    assert shared.unique().numel() == 1
    with pytest.raises(ConfigError):
        TimestepSchedule(min_start=0.9, max_start=0.5).check()


def test_weightings():
    a = torch.tensor([0.25, 0.81])
    assert torch.allclose(sds_weights(a, Weighting.SDS), torch.tensor([0.75, 0.19]))
    assert torch.allclose(sds_weights(a, Weighting.UNIFORM), torch.ones(2))
    assert torch.allclose(
        sds_weights(a, Weighting.FANTASIA3D), torch.tensor([0.5 * 0.75, 0.9 * 0.19])
    )


def test_gradient_nan_to_num_and_clip():
    eps = torch.tensor([[1.0, float("nan"), 5.0, float("inf")]])
    grad = sds_gradient(eps, torch.zeros_like(eps), torch.tensor([0.5]), grad_clip=1.0)
    assert grad.tolist() == [[0.5, 0.0, 1.0, 0.0]]


def test_surrogate_loss_gradient_is_grad_over_batch():
    latents = torch.randn(3, 4, 2, 2, requires_grad=True)
    grad = torch.randn(3, 4, 2, 2)
    loss = surrogate_loss(latents, grad)
    assert loss.item() == pytest.approx(0.5 * grad.pow(2).sum().item() / 3, rel=1e-5)
    loss.backward()
    assert torch.allclose(latents.grad, grad / 3, atol=1e-6)


def test_noise_x0_and_v_prediction_round_trip():
    x0, eps = torch.randn(2, 4, 3, 3), torch.randn(2, 4, 3, 3)
    a = torch.tensor([0.3, 0.9])
    noisy = noise_latents(x0, eps, a)
    assert torch.allclose(noisy[1], math.sqrt(0.9) * x0[1] + math.sqrt(0.1) * eps[1], atol=1e-6)
    assert torch.allclose(predict_x0(noisy, eps, a), x0, atol=1e-5)
    v = a.sqrt()[:, None, None, None] * eps - (1 - a).sqrt()[:, None, None, None] * x0
    assert torch.allclose(to_epsilon(v, noisy, a, "v_prediction"), eps, atol=1e-5)
    assert to_epsilon(v, noisy, a, "epsilon") is v


def test_resolve_dtype():
    assert resolve_dtype(Precision.AUTO, "cpu") == torch.float32
    assert resolve_dtype(Precision.AUTO, "cuda") == torch.float16
    assert resolve_dtype(Precision.BF16, "cpu") == torch.bfloat16


@pytest.fixture(scope="module")
def vae():
    torch.manual_seed(1)
    return tiny_vae().eval().requires_grad_(False)


def _encode_grad(vae, images, config, seed=0):
    images = images.clone().requires_grad_(True)
    latents = encode_images(vae, images, config, torch.Generator().manual_seed(seed))
    weights = torch.linspace(-1, 1, latents.numel()).reshape(latents.shape)
    (latents * weights).sum().backward()
    return latents.detach(), images.grad


def test_vae_chunked_and_checkpointed_encoding_match_the_direct_one(vae):
    images = torch.rand(5, 3, 16, 16)
    ref_lat, ref_grad = _encode_grad(vae, images, VaeEncodeConfig(sample_posterior=False))
    expected = vae.encode(images * 2 - 1).latent_dist.mean * vae.config.scaling_factor
    assert torch.allclose(ref_lat, expected, atol=1e-5)
    for config in (
        VaeEncodeConfig(chunk_size=2, sample_posterior=False),
        VaeEncodeConfig(chunk_size=1, checkpoint=True, sample_posterior=False),
    ):
        lat, grad = _encode_grad(vae, images, config)
        assert torch.allclose(lat, ref_lat, atol=1e-5)
        assert torch.allclose(grad, ref_grad, atol=1e-5)


def test_vae_frames_with_grad_limits_the_gradient_to_k_frames(vae):
    images = torch.rand(6, 3, 16, 16)
    ref_lat, ref_grad = _encode_grad(vae, images, VaeEncodeConfig(sample_posterior=False))
    lat, grad = _encode_grad(
        vae, images, VaeEncodeConfig(chunk_size=2, frames_with_grad=2, sample_posterior=False)
    )
    assert torch.allclose(lat, ref_lat, atol=1e-5)  # values unchanged
    has_grad = grad.flatten(1).abs().sum(1) > 0
    assert int(has_grad.sum()) == 2
    assert torch.allclose(grad[has_grad], ref_grad[has_grad], atol=1e-5)


def test_vae_posterior_sample_is_mean_plus_std_noise(vae):
    images = torch.rand(2, 3, 16, 16)
    lat = encode_images(vae, images, VaeEncodeConfig(), torch.Generator().manual_seed(3))
    dist = vae.encode(images * 2 - 1).latent_dist
    noise = torch.randn(dist.mean.shape, generator=torch.Generator().manual_seed(3))
    assert torch.allclose(
        lat, (dist.mean + dist.std * noise) * vae.config.scaling_factor, atol=1e-5
    )
