"""The priors' levers: those that keep the result give the same loss and gradients as
without them; the opt-in ones that change it do what they say (tiny priors, CPU)."""

from __future__ import annotations

import pytest
import torch

import textmesh4d.guidance.vae_memory as vae_memory
from textmesh4d.guidance.base import GuidanceInput
from textmesh4d.guidance.registry import build_guidance
from textmesh4d.guidance.score_distillation import Precision, VaeEncodeConfig, WeightSource
from textmesh4d.guidance.sds import SDSConfig
from textmesh4d.render.camera import Cameras

VIEWS = 3


def _sds(**kwargs):
    vae = kwargs.pop("vae", VaeEncodeConfig())
    config = SDSConfig(
        weights=WeightSource.TINY_RANDOM, precision=Precision.FP32, resolution=16, vae=vae, **kwargs
    )
    return build_guidance(config, "a corgi")


def _inputs(device) -> tuple[torch.Tensor, Cameras]:
    """The frames (VIEWS,1,16,16,3), requiring grad, and the cameras of every step here."""
    frames = torch.rand(VIEWS, 1, 16, 16, 3, generator=torch.Generator().manual_seed(2))
    frames = frames.to(device).requires_grad_()
    cams = Cameras.orbit(torch.tensor([0.0, 10.0, 20.0]), torch.tensor([0.0, 90.0, 180.0]))
    return frames, cams.to(device)


def _step(guidance):
    """(loss, d loss / d frames, encoder calls, UNet batch sizes) of one call."""
    calls, batches = [0], []
    parts = guidance.components
    h1 = parts.vae.encoder.register_forward_pre_hook(
        lambda m, a: calls.__setitem__(0, calls[0] + 1)
    )
    h2 = parts.unet.register_forward_pre_hook(lambda m, a: batches.append(a[0].shape[0]))
    frames, cams = _inputs("cpu")
    out = guidance(GuidanceInput(frames, cams, 5, 10))
    out.loss.backward()
    h1.remove()
    h2.remove()
    return out.loss.detach(), frames.grad, calls[0], batches


@pytest.mark.parametrize("free, recomputes", [(2**50, False), (0, True)])
def test_checkpoint_auto_gives_the_same_loss_and_gradients(monkeypatch, free, recomputes):
    monkeypatch.setattr(vae_memory, "free_memory_bytes", lambda device: free)
    plain = _step(_sds(vae=VaeEncodeConfig(chunk_size=1)))
    checkpointed = _step(_sds(vae=VaeEncodeConfig(chunk_size=1, checkpoint=True)))
    auto = _step(_sds(vae=VaeEncodeConfig(chunk_size=1, checkpoint=True, checkpoint_auto=True)))
    for other in (checkpointed, auto):
        torch.testing.assert_close(other[0], plain[0], rtol=1e-6, atol=0)
        torch.testing.assert_close(other[1], plain[1], rtol=1e-5, atol=1e-7)
    assert plain[2] == VIEWS and checkpointed[2] == 2 * VIEWS  # one recompute per image
    assert auto[2] == (2 * VIEWS if recomputes else VIEWS)


def test_activation_bytes_follow_the_image_size():
    vae = _sds().components.vae
    small, large = (vae_memory.image_activation_bytes(vae, s, s) for s in (16, 32))
    # 4× the pixels: 4× the convolutions' activations, 16× the mid-block attention matrix
    assert 4.0 < large / small < 16.0


def test_views_per_step_of_all_views_changes_nothing():
    a, b = _step(_sds()), _step(_sds(views_per_step=VIEWS))
    torch.testing.assert_close(a[0], b[0], rtol=0, atol=0)
    torch.testing.assert_close(a[1], b[1], rtol=0, atol=0)


def test_views_per_step_scores_a_subset_and_skips_the_rest():
    loss, grad, calls, batches = _step(_sds(views_per_step=2))
    skipped = [i for i in range(VIEWS) if grad[i].abs().max() == 0]
    assert len(skipped) == 1  # one view: weight 0, no gradient
    assert calls == 1 and batches == [4]  # 2 views encoded, UNet on 2 views × guidance


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_bf16_sdpa_on_cuda_is_the_fp32_math_result_to_bf16_tolerance():
    """The UNet in bf16 with SDPA (flash / memory-efficient kernels) against fp32 with the
    math kernel: the same loss and gradients to bf16's precision (not bitwise)."""
    from textmesh4d.guidance.score_distillation import AttentionBackend

    results = []
    for precision, attention in ((Precision.FP32, AttentionBackend.MATH),
                                 (Precision.BF16, AttentionBackend.SDPA)):  # fmt: skip
        config = SDSConfig(
            weights=WeightSource.TINY_RANDOM, precision=precision, attention=attention,
            resolution=16, vae=VaeEncodeConfig(sample_posterior=False),
        )  # fmt: skip
        guidance = build_guidance(config, "a corgi", device="cuda")
        frames, cams = _inputs("cuda")
        out = guidance(GuidanceInput(frames, cams, 5, 10))
        out.loss.backward()
        results.append((out.loss.detach().cpu(), frames.grad.cpu()))
    (loss32, grad32), (loss16, grad16) = results
    torch.testing.assert_close(loss16, loss32, rtol=2e-2, atol=0)
    torch.testing.assert_close(grad16, grad32, rtol=5e-2, atol=5e-2 * float(grad32.abs().max()))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_compiled_unet_on_cuda_gives_the_eager_result_to_float_tolerance():
    results = []
    for compiled in (False, True):
        config = SDSConfig(
            weights=WeightSource.TINY_RANDOM, precision=Precision.FP32, resolution=16,
            vae=VaeEncodeConfig(sample_posterior=False),
        )  # fmt: skip
        config.loading.compile = compiled
        guidance = build_guidance(config, "a corgi", device="cuda")
        assert compiled == hasattr(guidance.components.unet, "_orig_mod")
        frames, cams = _inputs("cuda")
        out = guidance(GuidanceInput(frames, cams, 5, 10))
        out.loss.backward()
        results.append((out.loss.detach().cpu(), frames.grad.cpu()))
    torch.testing.assert_close(results[1][0], results[0][0], rtol=1e-4, atol=0)
    torch.testing.assert_close(results[1][1], results[0][1], rtol=1e-3, atol=1e-6)
