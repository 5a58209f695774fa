"""Reference guidance: analytic losses and gradients, gradient noise statistics, file round trips."""

from __future__ import annotations

import json

import pytest
import torch

from textmesh4d.errors import ReferenceDataError
from textmesh4d.geometry import primitives
from textmesh4d.guidance.base import GuidanceInput
from textmesh4d.guidance.reference import ReferenceGuidance, ReferenceGuidanceConfig, read_cameras
from textmesh4d.render import Cameras, render


def _cams(n: int, res: int = 8) -> Cameras:
    return Cameras.orbit(torch.zeros(n), torch.linspace(0, 270, n), 2.0, 40.0, (res, res))


def _guidance(n=3, length=2, res=8, **cfg) -> ReferenceGuidance:
    targets = torch.full((n, length, res, res, 3), 0.5)
    alpha = torch.zeros(n, length, res, res, 1)
    alpha[..., : res // 2, :, :] = 1.0
    return ReferenceGuidance(targets, _cams(n, res), alpha, ReferenceGuidanceConfig(**cfg))


def _inputs(frames, view_ids, alpha=None):
    return GuidanceInput(
        frames, _cams(frames.shape[0], frames.shape[2]), 0, 10, alpha=alpha, view_ids=view_ids
    )


@pytest.mark.parametrize("loss", ["l1", "l2"])
@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_loss_and_gradient_are_analytic(loss, reduction):
    g = _guidance(loss=loss, reduction=reduction, mask_weight=0.0)
    frames = torch.full((2, 2, 8, 8, 3), 0.7, requires_grad=True)
    out = g(_inputs(frames, torch.tensor([2, 0])))
    per_element = 0.2 if loss == "l1" else 0.04
    elements = 2 * 8 * 8 * 3  # per video
    expected = per_element * elements if reduction == "sum" else per_element
    torch.testing.assert_close(out.loss, torch.tensor(expected))
    out.loss.backward()
    derivative = 1.0 if loss == "l1" else 2 * 0.2
    scale = 1.0 / 2 if reduction == "sum" else 1.0 / frames.numel()
    torch.testing.assert_close(frames.grad, torch.full_like(frames, derivative * scale))


def test_mask_loss_on_alpha():
    g = _guidance(mask_weight=2.0, reduction="mean")
    frames = torch.full((1, 2, 8, 8, 3), 0.5)  # RGB matches exactly
    alpha = torch.ones(1, 2, 8, 8, 1)  # target alpha is 1 on the top half, 0 below
    out = g(_inputs(frames, torch.tensor([1]), alpha))
    torch.testing.assert_close(out.loss, torch.tensor(2.0 * 0.5))
    assert out.logs["mask"] == pytest.approx(0.5)


def test_gradient_noise_is_seeded_gaussian_and_leaves_the_loss():
    sigma = 0.3
    clean = _guidance(mask_weight=0.0, res=32)
    frames = torch.rand(2, 2, 32, 32, 3, generator=torch.Generator().manual_seed(1))

    def grad_of(guidance):
        x = frames.clone().requires_grad_(True)
        out = guidance(_inputs(x, torch.tensor([0, 1])))
        out.loss.backward()
        return out.loss.detach(), x.grad

    loss0, g0 = grad_of(clean)
    loss1, g1 = grad_of(_guidance(mask_weight=0.0, res=32, noise_sigma=sigma, seed=5))
    _, g2 = grad_of(_guidance(mask_weight=0.0, res=32, noise_sigma=sigma, seed=5))
    _, g3 = grad_of(_guidance(mask_weight=0.0, res=32, noise_sigma=sigma, seed=6))
    torch.testing.assert_close(loss1, loss0)
    eps = (g1 - g0) / (sigma / 2)  # "sum" reduction over B = 2 videos: d loss/d element = 1/2
    n = eps.numel()  # 12288 draws: mean within 4/sqrt(n), std within 5 %
    assert abs(float(eps.mean())) < 4 / n**0.5
    assert abs(float(eps.std()) - 1.0) < 0.05
    # independent per pixel: neighbouring pixels are uncorrelated
    corr = float((eps[..., 1:, :, :] * eps[..., :-1, :, :]).mean())
    assert abs(corr) < 4 / n**0.5
    torch.testing.assert_close(g2, g1)  # same seed, same noise
    assert not torch.allclose(g3, g1)


def test_propose_cameras_draws_distinct_known_views():
    g = _guidance(n=5)
    gen = torch.Generator().manual_seed(0)
    proposal = g.propose_cameras(0, 3, gen)
    ids = proposal.view_ids
    assert ids.shape == (3,) and len(set(ids.tolist())) == 3 and int(ids.max()) < 5
    torch.testing.assert_close(proposal.cameras.c2w, g.cameras.c2w[ids])
    assert len(g.propose_cameras(0, 8, gen).view_ids) == 8  # more than N: with replacement


def test_from_sequence_renders_the_targets_exactly():
    v, f = primitives.icosphere(1, radius=0.5)
    frames = torch.stack([v, v * 1.2])
    colors = (v + 1) / 2
    cams = _cams(2, 16)
    g = ReferenceGuidance.from_sequence(frames, f, cams, vertex_colors=colors)
    assert g.targets.shape == (2, 2, 16, 16, 3) and g.alpha.shape == (2, 2, 16, 16, 1)
    direct = render(frames, f, cams[1].repeat_interleave(2), vertex_colors=colors)
    torch.testing.assert_close(g.targets[1], direct.rgb)
    # the same frames rendered the same way score zero
    out = g(
        GuidanceInput(
            direct.rgb[None], cams[1], 0, 1, alpha=direct.alpha[None], view_ids=torch.tensor([1])
        )
    )
    assert float(out.loss) == pytest.approx(0.0, abs=1e-10)


def test_folder_round_trip(tmp_path):
    targets = torch.rand(2, 3, 8, 8, 3, generator=torch.Generator().manual_seed(0))
    alpha = (torch.rand(2, 3, 8, 8, 1, generator=torch.Generator().manual_seed(1)) > 0.3).float()
    cfg = ReferenceGuidanceConfig(background=(1.0, 1.0, 1.0))
    bg = torch.ones(3)
    composite = targets * alpha + bg * (1 - alpha)
    g = ReferenceGuidance(composite, _cams(2), alpha, cfg)
    folder = g.save(tmp_path / "ref")
    names = sorted(p.name for p in folder.iterdir())
    assert names[0] == "cameras.json" and names[1:] == [
        f"view{v:02d}_frame{i:04d}.png" for v in range(2) for i in range(3)
    ]
    back = ReferenceGuidance.from_folder(folder, cfg)
    torch.testing.assert_close(back.targets, composite, atol=1 / 255, rtol=0)
    torch.testing.assert_close(back.alpha, alpha)
    torch.testing.assert_close(back.cameras.c2w, g.cameras.c2w, atol=1e-5, rtol=0)
    torch.testing.assert_close(back.cameras.intrinsics(), g.cameras.intrinsics())
    with pytest.raises(Exception, match="exists"):
        g.save(tmp_path / "ref")


def test_orbit_cameras_file_and_resized_images(tmp_path):
    data = {
        "resolution": [16, 16],
        "views": [{"elevation": 10, "azimuth": 30, "distance": 2.5, "fov": 35}],
    }
    (tmp_path / "cameras.json").write_text(json.dumps(data))
    cams = read_cameras(tmp_path / "cameras.json")
    expected = Cameras.orbit(10.0, 30.0, 2.5, 35.0, (16, 16))
    torch.testing.assert_close(cams.c2w, expected.c2w)
    torch.testing.assert_close(cams.focal, expected.focal)
    from PIL import Image

    Image.new("RGB", (8, 8), (255, 0, 0)).save(tmp_path / "view00_frame0000.png")
    g = ReferenceGuidance.from_folder(tmp_path)
    assert g.alpha is None and g.resolution == (8, 8)
    torch.testing.assert_close(g.cameras.focal, expected.focal / 2)  # intrinsics follow the images
    # renders at another resolution are compared with resized targets
    out = g(GuidanceInput(torch.zeros(1, 1, 4, 4, 3), cams, 0, 1, view_ids=torch.tensor([0])))
    torch.testing.assert_close(out.loss, torch.tensor(4 * 4 * 1.0))  # red vs black: 1 per pixel


def test_malformed_folders_are_reference_errors(tmp_path):
    with pytest.raises(ReferenceDataError, match="does not exist"):
        ReferenceGuidance.from_folder(tmp_path / "missing")
    with pytest.raises(ReferenceDataError, match="cameras.json"):
        ReferenceGuidance.from_folder(tmp_path)
    _guidance(n=2, length=2).save(tmp_path / "ref")
    (tmp_path / "ref" / "view01_frame0001.png").unlink()
    with pytest.raises(ReferenceDataError, match="view01_frame0001"):
        ReferenceGuidance.from_folder(tmp_path / "ref")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "cameras.json").write_text(
        '{"resolution": [4, 4], "views": [{"azimuth": 1}]}'
    )
    with pytest.raises(ReferenceDataError, match="malformed"):
        read_cameras(tmp_path / "bad" / "cameras.json")
    with pytest.raises(ReferenceDataError):
        _guidance()(_inputs(torch.zeros(2, 2, 8, 8, 3), None))  # 2 videos, 3 views, no ids
