"""Gradient-noise kinds: per-pixel std exactly 1 for every kind, and their spatial correlation."""

from __future__ import annotations

import pytest
import torch

from textmesh4d.errors import ConfigError
from textmesh4d.guidance.base import GuidanceInput
from textmesh4d.guidance.noise import gradient_noise, mixing_matrix
from textmesh4d.guidance.reference import ReferenceGuidance, ReferenceGuidanceConfig
from textmesh4d.render import Cameras

CPU = torch.device("cpu")


def _draw(kind: str, n: int, size: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    shape = (n, size, size, 3)
    return gradient_noise(shape, kind, gen, mixing_matrix(3), dtype=torch.float64, device=CPU)


def _neighbour_correlation(eps: torch.Tensor, lag: int = 1) -> float:
    """Correlation of pixels ``lag`` apart in x and in y, over images (..., H, W, 3)."""
    x = (eps[..., lag:, :] * eps[..., :-lag, :]).mean()
    y = (eps[..., lag:, :, :] * eps[..., :-lag, :, :]).mean()
    return float((x + y) / 2 / (eps * eps).mean())


@pytest.mark.parametrize("kind", ["pixel", "latent", "low-frequency"])
def test_every_pixel_and_channel_has_unit_std(kind):
    # 3000 draws per pixel: the sample std is within 1.3 % of the true one (one s.e.);
    # bilinear upsampling alone would leave variances between 1/4 and 1 across a cell
    eps = _draw(kind, 3000, 20)
    std = eps.std(dim=0)  # (20,20,3)
    assert float((std - 1).abs().max()) < 0.07
    assert abs(float(std.mean()) - 1) < 0.01
    assert float(eps.mean(dim=0).abs().max()) < 0.1  # zero mean: 5.5 s.e.


def test_latent_noise_is_correlated_over_its_cells_and_low_frequency_longer():
    pixel, latent, low = (_draw(k, 200, 64) for k in ("pixel", "latent", "low-frequency"))
    assert abs(_neighbour_correlation(pixel)) < 0.02
    assert _neighbour_correlation(latent) > 0.9  # 8-pixel cells: neighbours nearly equal
    assert _neighbour_correlation(low) > 0.99
    # 8 pixels apart (one latent cell): latent has decorrelated much, low-frequency hardly
    assert _neighbour_correlation(latent, 8) < 0.5 < 0.9 < _neighbour_correlation(low, 8)


def test_draws_are_seeded_and_independent_per_image():
    a, b = _draw("latent", 4, 16, seed=1), _draw("latent", 4, 16, seed=1)
    assert torch.equal(a, b)
    assert not torch.allclose(a[0], a[1])  # each image its own draw
    assert not torch.equal(a, _draw("latent", 4, 16, seed=2))
    with pytest.raises(ConfigError):
        gradient_noise((2, 8, 8, 3), "blue", torch.Generator(), dtype=torch.float32, device=CPU)


def _guidance(res: int, **cfg) -> ReferenceGuidance:
    cams = Cameras.orbit(torch.zeros(2), torch.tensor([0.0, 90.0]), 2.0, 40.0, (res, res))
    targets = torch.full((2, 3, res, res, 3), 0.5)
    return ReferenceGuidance(targets, cams, None, ReferenceGuidanceConfig(**cfg))


@pytest.mark.parametrize("kind", ["pixel", "latent", "low-frequency"])
def test_the_reference_guidance_adds_sigma_times_the_kind(kind):
    res, sigma = 32, 0.4
    frames = torch.rand(2, 3, res, res, 3, generator=torch.Generator().manual_seed(0))

    def grad(**cfg):
        x = frames.clone().requires_grad_(True)
        guidance = _guidance(res, **cfg)
        cams = guidance.cameras
        guidance(GuidanceInput(x, cams, 0, 10, view_ids=torch.tensor([0, 1]))).loss.backward()
        return x.grad

    clean = grad()
    eps = (grad(noise_sigma=sigma, noise=kind, seed=4) - clean) / (sigma / 2)  # 1/B, B = 2
    # exactly the kind's field, drawn from the guidance's seed (mixing from the same seed)
    gen = torch.Generator().manual_seed(4)
    want = gradient_noise(frames.shape, kind, gen, mixing_matrix(4), dtype=frames.dtype, device=CPU)
    torch.testing.assert_close(eps, want, rtol=0, atol=2e-5)
    corr = _neighbour_correlation(eps)
    assert (corr > 0.5) if kind != "pixel" else (abs(corr) < 0.05)
