"""FLOPs per step of each phase of a run's config, by component (see :mod:`textmesh4d.flops`).

:func:`phase_counts` reads a :class:`~textmesh4d.pipeline.config.PipelineConfig` (steps,
views, render and prior resolutions, the VAE encode settings, frames, faces) and returns
one :class:`~textmesh4d.flops.PhaseCount` per phase: ``neus-low`` and ``neus-high`` (the
NeuS steps before and after MVDream's switch of render resolution), ``refine`` and
``dynamic``. Full-size priors (pretrained or random weights) are counted on the meta
device; tiny priors (cpu-tiny) on the CPU with their real tiny modules.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import torch

from textmesh4d.flops import (
    ComponentCount,
    EncodeCount,
    Method,
    PhaseCount,
    count_flops,
    encode_components,
    meta_modules,
    parameter_bytes,
    unet_call,
    vae_encode,
)


@dataclass(frozen=True)
class MeasuredSamples:
    """NeuS volume samples of one training step, as measured (benchmarks/paper_scale.py)."""

    pixels: int
    """Rays of the step (views × side²)."""
    samples: int
    """Distinct samples evaluated with gradient in that step."""
    source: str
    """The measurement."""


NEUS_SAMPLES: tuple[MeasuredSamples, ...] = (
    MeasuredSamples(
        4 * 64 * 64,
        1_128_417 // 2,
        "paper_scale.py neus at d3868ac: 1,128,417 evaluations of 4×64², each chunk twice (checkpoint)",
    ),
    MeasuredSamples(
        4 * 256 * 256, 6_016_967, "paper_scale.py neus at a4fdb5e: 6,016,967 samples of 4×256²"
    ),
)
"""Samples per ray depend on the occupancy grid of the initial sphere; other sizes scale the
nearest measurement by the rays."""
NEUS_SAMPLE_BYTES = 11.6 * 1024
"""Activation bytes per NeuS sample with gradient (fp32; docs/performance.md, 11.4-11.8 KiB)."""
RENDER_FLOPS_PER_PIXEL = 150
"""Analytic: rasterized pixel's barycentrics, perspective-correct UVs, a bilinear texture
sample of 3 channels, shading and the antialias blend (forward)."""
RENDER_FLOPS_PER_FACE = 120
"""Analytic: projecting a face's 3 vertices (4×4 each) and its edge functions (forward)."""
BACKWARD_FACTOR = 2.0
"""Analytic backward of the elementwise code: about twice its forward."""
REGULARIZER_FLOPS_PER_FACE = 600
"""Analytic, per face and frame: G-SR, ARAP (a 3×3 polar decomposition), smoothness, dof."""


def neus_samples(pixels: int) -> tuple[int, str]:
    """(samples, source) of a NeuS step of ``pixels`` rays: the measurement nearest in rays,
    scaled by the rays."""
    best = min(NEUS_SAMPLES, key=lambda m: abs(math.log(pixels / m.pixels)))
    return round(best.samples * pixels / best.pixels), best.source


def neus_flops_per_sample(neus_config) -> tuple[float, float, float]:
    """(forward, backward, analytic hash-grid) FLOPs per NeuS training sample: SDF with its
    differentiable gradient (eikonal), color; counted on a batch of real CPU points."""
    key = repr(neus_config)
    if key not in _NEUS_CACHE:
        _NEUS_CACHE[key] = _count_neus(neus_config)
    return _NEUS_CACHE[key]


_NEUS_CACHE: dict[str, tuple[float, float, float]] = {}


def _count_neus(neus_config) -> tuple[float, float, float]:
    from textmesh4d.static.neus import NeuS

    n = 2048
    torch.manual_seed(0)
    neus = NeuS(neus_config)
    x = torch.rand(n, 3) * 1.2 - 0.6

    def forward():
        sdf, grad, features = neus.sdf_and_gradient(x, create_graph=True)
        rgb = neus.color(x, features)
        return sdf.sum() + (grad.norm(dim=-1) - 1).square().sum() + rgb.sum()

    fwd, loss = count_flops(forward)
    bwd, _ = count_flops(loss.backward)
    enc = neus_config.encoding
    hashgrid = 0.0
    if enc.kind == "hashgrid":
        h = enc.hashgrid
        # trilinear: 8 corners × (weight 3 + features 2F) per level, with ∇x and both backwards
        hashgrid = h.levels * 8 * (3 + 2 * h.features_per_level) * 2 * (1 + BACKWARD_FACTOR)
    return fwd / n, bwd / n, hashgrid


def _modules(prior, kind: str, dtype_name: str) -> dict:
    from textmesh4d.guidance.score_distillation import WeightSource

    if prior.loading.weights is WeightSource.TINY_RANDOM:
        return _tiny_modules(kind)
    return meta_modules(kind, dtype_name)


@lru_cache(maxsize=4)
def _tiny_modules(kind: str) -> dict:
    """The tiny UNet and VAE of a cpu-tiny prior, on the meta device (the same layers)."""
    from textmesh4d.guidance.tiny import CAMERA_DIM, tiny_unet2d, tiny_unet3d, tiny_vae

    with torch.device("meta"):
        vae = tiny_vae()
        if kind == "video":
            unet = tiny_unet3d()
        else:
            unet = tiny_unet2d(CAMERA_DIM if kind == "mvdream" else None)
    for module in (unet, vae):
        module.eval().requires_grad_(False)
    if kind == "mvdream":
        from textmesh4d.guidance.mvdream import set_multiview_attention

        set_multiview_attention(unet, 4)
    return {"unet": unet, "vae": vae}


@lru_cache(maxsize=16)
def _unet(unet, shape: tuple[int, ...]) -> tuple[float, int]:
    return unet_call(unet, shape)


@lru_cache(maxsize=16)
def _encode(vae, h: int, w: int) -> EncodeCount:
    return vae_encode(vae, h, w)


def _latent(vae, side_h: int, side_w: int) -> tuple[int, int, int]:
    factor = 2 ** (len(vae.config.block_out_channels) - 1)
    return int(vae.config.latent_channels), side_h // factor, side_w // factor


def _recomputes(vae, activations_fit: bool) -> bool:
    """Whether the encode recomputes (checkpoint, unless ``checkpoint_auto`` finds room)."""
    return vae.checkpoint and not (vae.checkpoint_auto and activations_fit)


def _image_prior(name, prior, kind, dtype_name, images: int, side: int, fit=False):
    """Components, weight bytes, peak activation bytes of an image prior on ``images`` views."""
    images = min(images, getattr(prior, "views_per_step", None) or images)
    m = _modules(prior, kind, dtype_name)
    c, h, w = _latent(m["vae"], side, side)
    unet_flops, unet_peak = _unet(m["unet"], (2 * images, c, h, w))
    enc = _encode(m["vae"], side, side)
    vae = prior.vae
    comps = encode_components(name, enc, images, _recomputes(vae, fit), vae.frames_with_grad)
    comps.append(ComponentCount(f"{name} UNet, batch {2 * images}, {h}×{w}", unet_flops))
    weights = parameter_bytes(m["unet"]) + parameter_bytes(m["vae"])
    return comps, weights, max(unet_peak, enc.activation_bytes)


def _render(name: str, images: int, side: int, faces: int) -> ComponentCount:
    forward = images * (side * side * RENDER_FLOPS_PER_PIXEL + faces * RENDER_FLOPS_PER_FACE)
    return ComponentCount(
        f"{name} ×{images} at {side}², {faces:,} faces",
        forward * (1 + BACKWARD_FACTOR),
        Method.ANALYTIC,
        "compiled rasterizer (custom autograd Function); per pixel and face, fwd + bwd",
    )


def _poisson(frames: int, faces: int) -> ComponentCount:
    vertices = faces // 2 + 2
    factor_nnz = 6 * vertices * math.log2(vertices)  # fill of a nested-dissection ordering
    per_frame = 2 * (54 * faces + 12 * factor_nnz)  # forward and backward alike
    return ComponentCount(
        f"Poisson solve fwd + bwd, {frames} frame(s)",
        frames * per_frame,
        Method.ANALYTIC,
        "GᵀMJ and MGy (9 nonzeros a face row, 3 columns) + 2 triangular solves of 3 columns "
        "each way, nnz(L) ≈ 6·V·log2 V assumed",
    )


def phase_counts(
    cfg, dtype_name: str = "float16", activations_fit: bool = False
) -> list[PhaseCount]:
    """One :class:`PhaseCount` per phase of ``cfg`` (a PipelineConfig), priors at
    ``dtype_name`` (the weights' bytes; the FLOPs do not depend on it). ``activations_fit``:
    the device holds the encoders' activations, so ``checkpoint_auto`` encodes recompute
    nothing (a large card); otherwise they are counted as checkpointed."""
    s, p = cfg.static, cfg.priors
    mv, two_d = p.mvdream, p.static_2d_config
    views = s.views.views
    faces = s.marching_cubes.target_faces
    fwd, bwd, hashgrid = neus_flops_per_sample(s.neus)
    mv_comps, mv_w, mv_a = _image_prior(
        "MVDream", mv, "mvdream", dtype_name, mv.n_views, mv.resolution, fit=activations_fit
    )
    sd_side = two_d.resolution or (16 if two_d.loading.weights.value == "tiny-random" else 512)
    sd_comps, sd_w, sd_a = _image_prior(
        "SD", two_d, "sd", dtype_name, views, sd_side, fit=activations_fit
    )
    static_weights = mv_w + sd_w
    cams = mv.cameras
    low_steps = min(s.optim.steps, cams.low_resolution_steps)
    phases = []
    for name, side, steps in (
        ("neus-low", min(cams.low_resolution, cams.render_resolution), low_steps),
        ("neus-high", cams.render_resolution, s.optim.steps - low_steps),
    ):
        samples, source = neus_samples(mv.n_views * side * side)
        neus = [
            ComponentCount(
                f"NeuS render {mv.n_views}×{side}², {samples:,} samples (fwd, recompute, bwd)",
                samples * (2 * fwd + bwd),
                note=f"per sample counted on the CPU; samples: {source}",
            ),
            ComponentCount(
                "NeuS hash-grid interpolation",
                samples * hashgrid,
                Method.ANALYTIC,
                "elementwise gathers the counter does not count",
            ),
        ]
        rays = mv.n_views * side * side
        chunk = min(s.neus.render.train_chunk_rays, rays) * samples / rays
        phases.append(
            PhaseCount(
                name,
                steps,
                tuple(neus + mv_comps + sd_comps),
                static_weights,
                max(mv_a, sd_a) + int(chunk * NEUS_SAMPLE_BYTES),
            )
        )
    refine_side = cams.render_resolution
    refine = [
        _render("mesh render", mv.n_views, refine_side, faces),
        _poisson(1, faces),
        ComponentCount(
            "dof regularizer", s.refine.dof_samples * 50 * (1 + BACKWARD_FACTOR), Method.ANALYTIC
        ),
    ]
    phases.append(
        PhaseCount(
            "refine",
            s.refine.steps,
            tuple(refine + mv_comps + sd_comps),
            static_weights,
            max(mv_a, sd_a),
        )
    )
    phases.append(dynamic_phase_count(cfg, dtype_name, activations_fit))
    return phases


def dynamic_phase_count(
    cfg, dtype_name: str = "float16", activations_fit: bool = False
) -> PhaseCount:
    """The dynamic phase of :func:`phase_counts` alone (a run from a mesh has no other)."""
    faces = cfg.static.marching_cubes.target_faces
    return _dynamic_phase(cfg.dynamic, cfg.priors.video, faces, dtype_name, activations_fit)


def _dynamic_phase(d, video, faces: int, dtype_name: str, fit: bool) -> PhaseCount:
    from textmesh4d.dynamic.windows import resolve_window
    from textmesh4d.guidance.video import native_frames

    m = _modules(video, "video", dtype_name)
    # a step renders, solves and scores its window's W frames, whatever L is
    frames = resolve_window(d.window, d.num_frames, native_frames(video))
    b = d.views_per_step
    c, h, w = _latent(m["vae"], video.height, video.width)
    unet_flops, unet_peak = _unet(m["unet"], (2 * b, c, frames, h, w))
    enc = _encode(m["vae"], video.height, video.width)
    vae = video.vae
    comps = [
        _render("mesh render", b * frames, d.resolution, faces),
        _poisson(frames, faces),
        ComponentCount(
            f"regularizers ×{frames} frames",
            frames * faces * REGULARIZER_FLOPS_PER_FACE * (1 + BACKWARD_FACTOR),
            Method.ANALYTIC,
            "G-SR, ARAP, smoothness, dof: elementwise and 3×3 per face",
        ),
        *encode_components("video", enc, b * frames, _recomputes(vae, fit), vae.frames_with_grad),
        ComponentCount(f"UNet3D, batch {2 * b}, {frames}×{h}×{w}", unet_flops),
    ]
    weights = parameter_bytes(m["unet"]) + parameter_bytes(m["vae"])
    return PhaseCount(
        "dynamic", d.steps, tuple(comps), weights, max(unet_peak, enc.activation_bytes)
    )


def run_flops(phases: list[PhaseCount]) -> float:
    """FLOPs of a whole run: every phase's step times its steps."""
    return sum(p.total_flops for p in phases)


def phase_dict(phase: PhaseCount) -> dict:
    """JSON-ready figures of one phase."""
    return {
        "phase": phase.phase,
        "steps": phase.steps,
        "step_flops": phase.step_flops,
        "total_flops": phase.total_flops,
        "weight_bytes": phase.weight_bytes,
        "activation_bytes": phase.activation_bytes,
        "components": [
            {"name": c.name, "flops": c.flops, "method": c.method.value, "note": c.note}
            for c in phase.components
        ],
    }
