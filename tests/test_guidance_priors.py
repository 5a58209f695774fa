"""Every prior on tiny random models: one contract (as diffusers' PipelineTesterMixin), plus
each prior's own known answers (view mixing, camera input, ldm keys, LoRA, video)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from textmesh4d.errors import ConfigError, ModelNotAvailableError
from textmesh4d.guidance.base import GuidanceInput
from textmesh4d.guidance.mvdream import (
    MultiViewAttnProcessor,
    MVDreamConfig,
    build_mvdream_unet,
    load_ldm_checkpoint,
    mvdream_camera,
)
from textmesh4d.guidance.registry import build_guidance
from textmesh4d.guidance.score_distillation import Precision, VaeEncodeConfig, WeightSource
from textmesh4d.guidance.sds import SDSConfig
from textmesh4d.guidance.tiny import TinyKind, tiny_components, tiny_unet2d
from textmesh4d.guidance.video import VideoSDSConfig
from textmesh4d.guidance.vsd import VSDConfig
from textmesh4d.render.camera import Cameras

TINY = {"weights": WeightSource.TINY_RANDOM, "precision": Precision.FP32, "seed": 0}
EXACT_VAE = VaeEncodeConfig(sample_posterior=False)


def _rand(*shape):
    """Fixed random frames: the same tensor on every call."""
    return torch.rand(*shape, generator=torch.Generator().manual_seed(11))


def _encode(vae, frames, size):
    """Reference latents: frames (N,H,W,3) → resize → VAE mean × scaling factor."""
    x = F.interpolate(frames.permute(0, 3, 1, 2), size=size, mode="bilinear", align_corners=False)
    return vae.encode(x * 2 - 1).latent_dist.mean * vae.config.scaling_factor


def _noised(guidance, latents, t, noise):
    a = guidance.components.alphas_cumprod[t].reshape((-1,) + (1,) * (latents.ndim - 1))
    return a.sqrt() * latents + (1 - a).sqrt() * noise, a


class GuidanceContract:
    """Checks every prior must pass. Subclasses give the config, inputs and the reference."""

    prompt = "a corgi"
    shared_timestep = False

    def make_config(self):
        raise NotImplementedError

    def make_inputs(self) -> GuidanceInput:
        raise NotImplementedError

    def reference_latents(self, guidance, frames):
        raise NotImplementedError

    def reference_grad(self, guidance, latents, t, noise, inputs):
        """The expected latent gradient w(t)(ε̂ − target), computed from the UNet directly."""
        raise NotImplementedError

    def run(self, config=None, inputs=None):
        guidance = build_guidance(config or self.make_config(), self.prompt)
        inputs = inputs or self.make_inputs()
        frames = inputs.frames.clone().requires_grad_(True)
        out = guidance(dataclasses.replace(inputs, frames=frames))
        out.loss.backward()
        return guidance, out, frames.grad

    def test_gradient_equals_the_reference_formula(self):
        config = self.make_config()
        guidance, out, grad = self.run(config)
        inputs = self.make_inputs()
        frames = inputs.frames.clone().requires_grad_(True)
        latents = self.reference_latents(guidance, frames)
        b = latents.shape[0]
        gen = torch.Generator().manual_seed(config.seed)
        lo, hi = config.distill.timesteps.integer_range(inputs.progress, 1000)
        t = torch.randint(lo, hi + 1, (1 if self.shared_timestep else b,), generator=gen).expand(b)
        noise = torch.randn(latents.shape, generator=gen)
        with torch.no_grad():
            expected = self.reference_grad(guidance, latents.detach(), t, noise, inputs)
        (latents * expected).sum().div(b).backward()
        assert out.logs["t"] == pytest.approx(float(t.float().mean()))
        # batched vs separate UNet calls differ by float rounding, amplified by the guidance scale
        assert float((grad - frames.grad).norm() / frames.grad.norm()) < 1e-3

    def test_gradient_reaches_every_frame_and_is_finite(self):
        _, out, grad = self.run()
        assert out.loss.ndim == 0 and torch.isfinite(out.loss)
        assert torch.isfinite(grad).all()
        assert (grad.flatten(2).abs().sum(-1) > 0).all()  # every (video, frame)

    def test_same_seed_same_loss_and_frozen_weights_get_no_gradient(self):
        g1, out1, grad1 = self.run()
        _, out2, grad2 = self.run()
        assert out1.loss.item() == out2.loss.item() and torch.equal(grad1, grad2)
        trainable = {id(p) for p in g1.parameters()}
        frozen = [
            p
            for m in (g1.components.unet, g1.components.vae)
            for p in m.parameters()
            if id(p) not in trainable
        ]
        assert frozen and all(p.grad is None for p in frozen)

    def test_reports_random_weights(self):
        guidance = build_guidance(self.make_config(), self.prompt)
        assert guidance.uses_random_weights
        info = guidance.describe()
        assert info["random_weights"] is True and "tiny random" in info["model"]

    def test_empty_prompt_and_bad_frames_are_errors(self):
        with pytest.raises(ConfigError, match="empty"):
            build_guidance(self.make_config(), " ")
        guidance = build_guidance(self.make_config(), self.prompt)
        inputs = self.make_inputs()
        with pytest.raises(ConfigError):
            guidance(dataclasses.replace(inputs, frames=inputs.frames[..., :2]))


# ----------------------------------------------------------------------- Stable Diffusion SDS
class TestStableDiffusionSDS(GuidanceContract):
    def make_config(self):
        return SDSConfig(**TINY, resolution=16, vae=EXACT_VAE)

    def make_inputs(self):
        cameras = Cameras.orbit(torch.tensor([10.0, 20.0]), torch.tensor([0.0, 180.0]), 2.0)
        return GuidanceInput(_rand(2, 1, 24, 24, 3), cameras, step=30, max_steps=100)

    def reference_latents(self, guidance, frames):
        return _encode(guidance.components.vae, frames[:, 0], (16, 16))

    def reference_grad(self, guidance, latents, t, noise, inputs):
        unet = guidance.components.unet
        noisy, a = _noised(guidance, latents, t, noise)
        text, uncond = guidance.prompts.select(
            inputs.cameras.elevation_deg, inputs.cameras.azimuth_deg, 2
        )
        eps_text = unet(noisy, t, encoder_hidden_states=text).sample
        eps_uncond = unet(noisy, t, encoder_hidden_states=uncond).sample
        eps = eps_text + 100.0 * (eps_text - eps_uncond)  # threestudio's convention
        return (1 - a) * (eps - noise)


# ----------------------------------------------------------------------- MVDream
def _four_views():
    return Cameras.orbit(torch.full((4,), 15.0), torch.tensor([-180.0, -90.0, 0.0, 90.0]), 2.0)


class TestMVDream(GuidanceContract):
    shared_timestep = True

    def make_config(self):
        return MVDreamConfig(**TINY, resolution=16, recon_loss=False, vae=EXACT_VAE)

    def make_inputs(self):
        return GuidanceInput(_rand(4, 1, 16, 16, 3), _four_views(), step=50, max_steps=100)

    def reference_latents(self, guidance, frames):
        return _encode(guidance.components.vae, frames[:, 0], (16, 16))

    def guided(self, guidance, latents, t, noise, inputs):
        unet = guidance.components.unet
        noisy, a = _noised(guidance, latents, t, noise)
        text, uncond = guidance.prompts.select(None, None, 4, view_dependent=False)
        camera = mvdream_camera(inputs.cameras.c2w)
        eps_text = unet(noisy, t, encoder_hidden_states=text, class_labels=camera).sample
        eps_uncond = unet(noisy, t, encoder_hidden_states=uncond, class_labels=camera).sample
        return noisy, a, eps_text, eps_uncond + 50.0 * (eps_text - eps_uncond)

    def reference_grad(self, guidance, latents, t, noise, inputs):
        _, a, _, eps = self.guided(guidance, latents, t, noise, inputs)
        return (1 - a) * (eps - noise)

    def test_batch_must_hold_whole_groups_of_views(self):
        guidance = build_guidance(self.make_config(), self.prompt)
        inputs = self.make_inputs()
        with pytest.raises(ConfigError, match="groups of 4"):
            guidance(
                dataclasses.replace(inputs, frames=inputs.frames[:3], cameras=inputs.cameras[0:3])
            )
        with pytest.raises(ConfigError, match="multiple of 4"):
            guidance.propose_cameras(0, 6)

    def test_proposed_cameras_are_four_evenly_spaced_views_per_object(self):
        guidance = build_guidance(self.make_config(), self.prompt)
        proposal = guidance.propose_cameras(0, 8)
        az = proposal.cameras.azimuth_deg.reshape(2, 4)
        steps = torch.remainder(az[:, 1:] - az[:, :-1], 360.0)
        assert torch.allclose(steps, torch.full_like(steps, 90.0), atol=1e-3)
        elevation = proposal.cameras.elevation_deg.reshape(2, 4)
        assert torch.allclose(elevation, elevation[:, :1].expand(2, 4), atol=1e-3)
        assert ((elevation >= -1e-3) & (elevation <= 30.001)).all()
        assert proposal.view_ids.tolist() == [0, 1, 2, 3, 0, 1, 2, 3]

    def test_proposed_resolution_grows_at_low_resolution_steps(self):
        config = self.make_config()
        config.cameras.render_resolution, config.cameras.low_resolution = 256, 64
        config.cameras.low_resolution_steps = 5000
        guidance = build_guidance(config, self.prompt)
        sides = [guidance.propose_cameras(s, 4).cameras.resolution for s in (0, 4999, 5000)]
        assert sides == [(64, 64), (64, 64), (256, 256)]
        config.cameras.render_resolution = 32  # never above render_resolution
        assert guidance.propose_cameras(0, 4).cameras.resolution == (32, 32)


class TestMVDreamReconstruction(TestMVDream):
    def make_config(self):
        return MVDreamConfig(
            **TINY, resolution=16, recon_loss=True, recon_std_rescale=0.5, vae=EXACT_VAE
        )

    def reference_grad(self, guidance, latents, t, noise, inputs):
        noisy, a, eps_text, eps = self.guided(guidance, latents, t, noise, inputs)
        x0 = (noisy - (1 - a).sqrt() * eps) / a.sqrt()
        x0_text = (noisy - (1 - a).sqrt() * eps_text) / a.sqrt()
        factor = (x0_text.std() + 1e-8) / (x0.std() + 1e-8)  # one object: std over all its views
        x0 = 0.5 * x0 * factor + 0.5 * x0
        return latents - x0  # loss ½‖x − x0‖²/B


def _attn_modules(unet):
    block = unet.down_blocks[0].attentions[0].transformer_blocks[0]
    return block.attn1, block.attn2


def test_multiview_processor_is_attention_over_all_views_tokens():
    from diffusers.models.attention_processor import AttnProcessor2_0

    torch.manual_seed(0)
    attn1, _ = _attn_modules(tiny_unet2d(16).eval())
    h = torch.randn(8, 5, 32)  # 2 objects × 4 views, 5 tokens
    with torch.no_grad():
        out = MultiViewAttnProcessor(4)(attn1, h)
        reference = AttnProcessor2_0()(attn1, h.reshape(2, 20, 32)).reshape(8, 5, 32)
        single = MultiViewAttnProcessor(1)(attn1, h)
        per_view = AttnProcessor2_0()(attn1, h)
    assert torch.allclose(out, reference, atol=1e-5)
    assert torch.allclose(single, per_view, atol=1e-5)


def test_self_attention_mixes_views_and_cross_attention_does_not():
    torch.manual_seed(0)
    attn1, attn2 = _attn_modules(tiny_unet2d(16).eval())
    processor = MultiViewAttnProcessor(4)
    h = torch.randn(4, 5, 32)
    h2 = h.clone()
    h2[1] += 1.0  # change view 2 only
    context = torch.randn(4, 7, 32)
    with torch.no_grad():
        self_a, self_b = processor(attn1, h), processor(attn1, h2)
        cross_a, cross_b = processor(attn2, h, context), processor(attn2, h2, context)
    assert not torch.allclose(self_a[0], self_b[0], atol=1e-4)  # view 1 sees view 2
    assert torch.equal(cross_a[0], cross_b[0])  # cross-attention stays per view
    assert not torch.allclose(cross_a[1], cross_b[1])


def test_mvdream_unet_mixes_views_only_through_self_attention_and_reads_the_camera():
    from diffusers.models.attention_processor import AttnProcessor2_0

    guidance = build_guidance(MVDreamConfig(**TINY, resolution=16), "a corgi")
    unet = guidance.components.unet
    x = torch.randn(4, 4, 8, 8)
    x2 = x.clone()
    x2[1] += 1.0
    t = torch.full((4,), 500)
    text = guidance.prompts.text.expand(4, -1, -1)
    camera = mvdream_camera(_four_views().c2w)
    with torch.no_grad():
        a = unet(x, t, text, class_labels=camera).sample
        b = unet(x2, t, text, class_labels=camera).sample
        moved = camera.clone()
        moved[0] = mvdream_camera(Cameras.orbit(60.0, 30.0, 2.0).c2w)[0]
        c = unet(x, t, text, class_labels=moved).sample
        unet.set_attn_processor(AttnProcessor2_0())
        d = unet(x, t, text, class_labels=camera).sample
        e = unet(x2, t, text, class_labels=camera).sample
    assert not torch.allclose(a[0], b[0], atol=1e-5)  # multi-view: view 1 depends on view 2
    assert torch.allclose(d[0], e[0], atol=1e-6)  # per-view attention: nothing else mixes views
    assert not torch.allclose(a[0], c[0], atol=1e-5)  # camera embedding changes the output


def _mvdream_get_camera(elevation, azimuth):
    """MVDream's get_camera matrix for one view, written from its description (numpy)."""
    e, a = np.radians(elevation), np.radians(azimuth)
    pos = np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])
    forward = -pos / np.linalg.norm(pos)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, up, -forward], 1)
    c2w[:3, 3] = pos
    flip_yz = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=float)
    return (flip_yz @ c2w).reshape(16)


def test_mvdream_camera_matches_get_camera():
    # elevation 0, azimuth 0 (our front, +Z): threestudio's front camera on +X of its z-up
    # world, looking down -X with right = +Y and up = +Z
    front = mvdream_camera(Cameras.orbit(0.0, 0.0, 3.0).c2w)[0]
    assert torch.allclose(
        front, torch.tensor([0.0, 0, 1, 1, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1]), atol=1e-6
    )
    for elevation, azimuth in [(15.0, 0.0), (15.0, 90.0), (30.0, -135.0), (5.0, 200.0)]:
        cameras = Cameras.orbit(elevation, azimuth, 2.5)
        before = cameras.c2w.clone()
        ours = mvdream_camera(cameras.c2w)[0].double().numpy()
        # our azimuth a is MVDream's get_camera azimuth a + 90
        assert np.allclose(ours, _mvdream_get_camera(elevation, azimuth + 90.0), atol=1e-6)
        assert torch.equal(cameras.c2w, before)  # the caller's matrix is not normalized in place


# The ldm (original MVDream) names of the tiny UNet's modules, written out by hand:
# input_blocks 0 conv | 1 res+transformer | 2 downsample | 3 res; middle res/transformer/res;
# output_blocks 0,1 res (level 0) + upsample after 1 | 2,3 res+transformer (level 1).
LDM_TINY_PREFIXES = {
    "time_embedding.linear_1": "time_embed.0",
    "time_embedding.linear_2": "time_embed.2",
    "class_embedding.linear_1": "camera_embed.0",
    "class_embedding.linear_2": "camera_embed.2",
    "conv_in": "input_blocks.0.0",
    "down_blocks.0.resnets.0": "input_blocks.1.0",
    "down_blocks.0.attentions.0": "input_blocks.1.1",
    "down_blocks.0.downsamplers.0.conv": "input_blocks.2.0.op",
    "down_blocks.1.resnets.0": "input_blocks.3.0",
    "mid_block.resnets.0": "middle_block.0",
    "mid_block.attentions.0": "middle_block.1",
    "mid_block.resnets.1": "middle_block.2",
    "up_blocks.0.resnets.0": "output_blocks.0.0",
    "up_blocks.0.resnets.1": "output_blocks.1.0",
    "up_blocks.0.upsamplers.0.conv": "output_blocks.1.1.conv",
    "up_blocks.1.resnets.0": "output_blocks.2.0",
    "up_blocks.1.attentions.0": "output_blocks.2.1",
    "up_blocks.1.resnets.1": "output_blocks.3.0",
    "up_blocks.1.attentions.1": "output_blocks.3.1",
    "conv_norm_out": "out.0",
    "conv_out": "out.2",
}
LDM_RESNET = {
    "norm1": "in_layers.0",
    "conv1": "in_layers.2",
    "time_emb_proj": "emb_layers.1",
    "norm2": "out_layers.0",
    "conv2": "out_layers.3",
    "conv_shortcut": "skip_connection",
}


def _to_ldm(state_dict):
    out = {}
    for key, value in state_dict.items():
        prefix = max((p for p in LDM_TINY_PREFIXES if key.startswith(p + ".")), key=len)
        rest = key[len(prefix) + 1 :]
        if ".resnets." in prefix:
            head, _, tail = rest.partition(".")
            rest = f"{LDM_RESNET[head]}.{tail}"
        out[f"model.diffusion_model.{LDM_TINY_PREFIXES[prefix]}.{rest}"] = value.clone()
    return out


def test_ldm_checkpoint_loads_into_the_diffusers_unet(tmp_path):
    torch.manual_seed(3)
    source = tiny_unet2d(16).eval()
    ldm = _to_ldm(source.state_dict())
    ldm["first_stage_model.encoder.conv_in.weight"] = torch.zeros(1)  # other parts are ignored
    ldm["alphas_cumprod"] = torch.ones(1000)
    path = tmp_path / "tiny-4view.pt"
    torch.save(ldm, path)
    base = {k: v for k, v in tiny_unet2d().config.items() if not k.startswith("_")}
    unet = build_mvdream_unet(base, load_ldm_checkpoint(path)).eval()
    ref = source.state_dict()
    assert set(unet.state_dict()) == set(ref)
    assert all(torch.equal(unet.state_dict()[k], ref[k]) for k in ref)
    x, t, ctx, cam = (
        torch.randn(4, 4, 8, 8),
        torch.full((4,), 10),
        torch.randn(4, 77, 32),
        torch.randn(4, 16),
    )
    with torch.no_grad():
        assert torch.allclose(
            unet(x, t, ctx, class_labels=cam).sample,
            source(x, t, ctx, class_labels=cam).sample,
            atol=1e-5,
        )
    del ldm["model.diffusion_model.input_blocks.1.1.proj_in.weight"]
    torch.save(ldm, path)
    with pytest.raises(
        ModelNotAvailableError, match="lacks down_blocks.0.attentions.0.proj_in.weight"
    ):
        build_mvdream_unet(base, load_ldm_checkpoint(path))


# ----------------------------------------------------------------------- VSD
class TestVSD(GuidanceContract):
    def make_config(self):
        return VSDConfig(**TINY, resolution=16, vae=EXACT_VAE, lora_camera_dropout=0.0)

    def make_inputs(self):
        cameras = Cameras.orbit(torch.tensor([10.0, 20.0]), torch.tensor([30.0, -120.0]), 2.0)
        return GuidanceInput(_rand(2, 1, 16, 16, 3), cameras, step=70, max_steps=100)

    def reference_latents(self, guidance, frames):
        return _encode(guidance.components.vae, frames[:, 0], (16, 16))

    def reference_grad(self, guidance, latents, t, noise, inputs):
        unet = guidance.components.unet  # adapters off outside lora_mode: the pretrained UNet
        noisy, a = _noised(guidance, latents, t, noise)
        text, uncond = guidance.prompts.select(
            inputs.cameras.elevation_deg, inputs.cameras.azimuth_deg, 2
        )
        eps_text = unet(noisy, t, encoder_hidden_states=text).sample
        eps_uncond = unet(noisy, t, encoder_hidden_states=uncond).sample
        eps_pretrained = eps_uncond + 7.5 * (eps_text - eps_uncond)
        plain = guidance.prompts.text.expand(2, -1, -1)
        with guidance.lora_mode() as lora:
            eps_lora = lora(
                noisy,
                t,
                encoder_hidden_states=plain,
                class_labels=inputs.cameras.c2w.reshape(2, 16),
            ).sample
        return (1 - a) * (eps_pretrained - eps_lora)

    def test_lora_and_camera_embedding_get_gradients_the_frozen_unet_none(self):
        guidance, out, _ = self.run()
        assert out.logs["loss_lora"] > 0
        params = guidance.parameters()
        lora_b = [p for n, p in guidance.components.unet.named_parameters() if "lora_B" in n]
        assert lora_b and all(p.grad is not None and p.grad.abs().sum() > 0 for p in lora_b)
        assert all(
            p.grad is not None and p.grad.abs().sum() > 0
            for p in guidance.camera_embedding.parameters()
        )
        assert len(params) == len(guidance.lora_parameters) + 4
        trainable = {id(p) for p in params}
        assert all(
            p.grad is None for p in guidance.components.unet.parameters() if id(p) not in trainable
        )

    def test_lora_training_step_changes_the_lora_prediction_only(self):
        guidance, _, _ = self.run()
        opt = torch.optim.SGD(guidance.parameters(), lr=1.0)
        x, t = torch.randn(1, 4, 8, 8), torch.tensor([400])
        text = guidance.prompts.text
        cam = torch.randn(1, 16)
        with torch.no_grad():
            base_before = guidance.components.unet(x, t, text).sample
            with guidance.lora_mode() as lora:
                lora_before = lora(x, t, text, class_labels=cam).sample
        opt.step()
        with torch.no_grad():
            base_after = guidance.components.unet(x, t, text).sample
            with guidance.lora_mode() as lora:
                lora_after = lora(x, t, text, class_labels=cam).sample
        assert torch.equal(base_before, base_after)
        assert not torch.allclose(lora_before, lora_after)


# ----------------------------------------------------------------------- video SDS
class TestVideoSDS(GuidanceContract):
    def make_config(self):
        return VideoSDSConfig(
            **TINY, height=16, width=32, vae=VaeEncodeConfig(chunk_size=1, sample_posterior=False)
        )

    def make_inputs(self):
        cameras = Cameras.orbit(10.0, 20.0, 2.0)
        return GuidanceInput(_rand(1, 4, 20, 36, 3), cameras, step=10, max_steps=100)

    def reference_latents(self, guidance, frames):
        lat = _encode(guidance.components.vae, frames[0], (16, 32))  # (L, 4, 8, 16)
        return lat.permute(1, 0, 2, 3)[None]  # (1, 4, L, 8, 16)

    def reference_grad(self, guidance, latents, t, noise, inputs):
        unet = guidance.components.unet
        noisy, a = _noised(guidance, latents, t, noise)
        eps_text = unet(
            noisy, t, encoder_hidden_states=guidance.prompts.text.expand(len(t), -1, -1)
        ).sample
        eps_uncond = unet(
            noisy, t, encoder_hidden_states=guidance.prompts.uncond.expand(len(t), -1, -1)
        ).sample
        return (1 - a) * (eps_text + 100.0 * (eps_text - eps_uncond) - noise)

    def test_frames_with_grad_limits_the_differentiated_frames(self):
        config = dataclasses.replace(
            self.make_config(), vae=VaeEncodeConfig(chunk_size=1, frames_with_grad=2)
        )
        _, out, grad = self.run(config)
        assert int((grad.flatten(2).abs().sum(-1) > 0).sum()) == 2  # over all (video, frame)
        assert torch.isfinite(out.loss)

    def test_single_frame_is_an_error(self):
        guidance = build_guidance(self.make_config(), self.prompt)
        with pytest.raises(ConfigError, match="at least 2 frames"):
            guidance(GuidanceInput(_rand(1, 1, 16, 32, 3), Cameras.orbit(0.0, 0.0), 0, 10))


class TestVideoSDSTwoVideos(TestVideoSDS):
    """B = 2 videos: one t and one weight w(t) per video, broadcast over (C, L, H, W)."""

    def make_inputs(self):
        cameras = Cameras.orbit(torch.tensor([10.0, 30.0]), torch.tensor([20.0, -60.0]), 2.0)
        return GuidanceInput(_rand(2, 3, 16, 32, 3), cameras, step=10, max_steps=100)

    def reference_latents(self, guidance, frames):
        lat = _encode(
            guidance.components.vae, frames.reshape(6, 16, 32, 3), (16, 32)
        )  # (B·L, 4, 8, 16)
        return lat.reshape(2, 3, 4, 8, 16).permute(0, 2, 1, 3, 4)

    def reference_grad(self, guidance, latents, t, noise, inputs):
        assert t[0] != t[1]  # the case worth checking: different weights per video
        return super().reference_grad(guidance, latents, t, noise, inputs)


def test_tiny_components_are_reproducible_and_leave_the_global_rng_alone():
    torch.manual_seed(5)
    state = torch.random.get_rng_state()
    a = tiny_components(TinyKind.SD, seed=1)
    assert torch.equal(torch.random.get_rng_state(), state)
    b = tiny_components(TinyKind.SD, seed=1)
    assert all(
        torch.equal(x, y)
        for x, y in zip(a.unet.state_dict().values(), b.unet.state_dict().values())
    )


def test_mvdream_loads_an_ldm_checkpoint_beside_a_stable_diffusion_folder(tmp_path):
    from textmesh4d.guidance.tiny import save_tiny_pipeline

    folder = save_tiny_pipeline(tmp_path / "sd", TinyKind.SD)
    torch.manual_seed(3)
    source = tiny_unet2d(16).eval()
    torch.save(_to_ldm(source.state_dict()), tmp_path / "tiny-4view.pt")
    config = MVDreamConfig(
        model=str(folder),
        checkpoint=str(tmp_path),
        checkpoint_file="tiny-4view.pt",
        precision=Precision.FP32,
        resolution=16,
    )
    guidance = build_guidance(config, "a corgi")
    loaded = guidance.components.unet.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in source.state_dict().items())
    assert "tiny-4view.pt" in guidance.describe()["model"]
    out = guidance(GuidanceInput(_rand(4, 1, 16, 16, 3), _four_views(), 0, 10))
    assert torch.isfinite(out.loss)
