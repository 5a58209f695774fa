"""NeuS: a signed distance field and a color field, rendered by volume rendering.

The scene lives inside a sphere of radius ``bound_radius`` around the origin. A point
``x`` (N,3) is encoded once (multi-resolution hash grid or sinusoidal frequencies) and
read by two MLPs:

- the **SDF network** sees ``[x, enc(x)]`` and is geometrically initialized to the
  signed distance of a sphere of radius ``sphere_init_radius`` (negative inside);
- the **color network** sees ``enc(x)`` and gives view-independent RGB in [0, 1], so the
  same field can later be looked up at points of an extracted mesh.

Rendering follows NeuS: per ray section the opacity is
``alpha = clip((Φ_s(prev) − Φ_s(next) + 1e-5) / (Φ_s(prev) + 1e-5), 0, 1)`` with
``Φ_s(v) = sigmoid(v·inv_s)``, ``prev/next = sdf ∓ cos·δ/2`` and the cosine annealed from
a ray-independent half-cosine to the true one; ``inv_s = exp(10·v)`` is learned (v starts
at 0.3). Samples are placed uniformly (stratified in training) along each ray's chord of
the bounding sphere and only those in cells of an **occupancy grid** near the surface are
evaluated, so empty space costs nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from textmesh4d.config import param
from textmesh4d.errors import ConfigError
from textmesh4d.render.camera import Cameras

# Primes of the spatial hash of Instant-NGP (Müller et al. 2022); the first is 1 so that
# one axis stays coherent in memory.
_HASH_PRIMES = (1, 2654435761, 805459861)


# --------------------------------------------------------------------------- encodings
@dataclass
class HashGridConfig:
    """A multi-resolution hash grid (Instant-NGP)."""

    levels: int = param(16, ge=1, le=32)
    """Number of resolution levels."""
    features_per_level: int = param(2, ge=1, le=8)
    """Features stored per grid vertex and level."""
    log2_hashmap_size: int = param(19, ge=4, le=24)
    """log2 of the table size per level; coarse levels that fit are indexed densely."""
    base_resolution: int = param(16, ge=2)
    """Grid resolution of the coarsest level."""
    per_level_scale: float = param(1.447269237440378, gt=1.0, le=4.0)
    """Resolution factor from one level to the next."""
    init_range: float = param(1e-4, gt=0)
    """Table entries start uniform in ±init_range."""


@dataclass
class EncodingConfig:
    """How a point is encoded before the MLPs read it."""

    kind: Literal["hashgrid", "frequency"] = "hashgrid"
    """``hashgrid`` (multi-resolution hash grid) or ``frequency`` (sin/cos positional encoding)."""
    hashgrid: HashGridConfig = field(default_factory=HashGridConfig)
    """Settings of the hash grid (kind = hashgrid)."""
    frequencies: int = param(6, ge=1, le=16)
    """Octaves of the positional encoding (kind = frequency): sin/cos(2^k·π·x/R), k < frequencies."""
    backend: Literal["torch", "tcnn", "auto"] = "torch"
    """Hash-grid implementation: pure PyTorch, tiny-cuda-nn, or tiny-cuda-nn when importable on CUDA."""


class HashGridEncoding(nn.Module):
    """Multi-resolution hash encoding of points in the unit cube, pure PyTorch.

    ``forward(u)``: u (N,3) in [0,1] → (N, levels·features_per_level) features,
    trilinearly interpolated from each level's grid.
    """

    def __init__(self, config: HashGridConfig) -> None:
        super().__init__()
        self.config = config
        table = 2**config.log2_hashmap_size
        resolutions, sizes = [], []
        for level in range(config.levels):
            res = int(math.floor(config.base_resolution * config.per_level_scale**level))
            resolutions.append(res)
            sizes.append(min(table, (res + 1) ** 3))
        self.resolutions = resolutions
        self.sizes = sizes
        # one parameter per level: the backward of a lookup then touches only that level's table
        self.tables = nn.ParameterList(
            nn.Parameter(
                torch.empty(size, config.features_per_level).uniform_(
                    -config.init_range, config.init_range
                )
            )
            for size in sizes
        )
        corners = torch.tensor(
            [[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=torch.long
        )
        self.register_buffer("corners", corners, persistent=False)

    @property
    def out_dim(self) -> int:
        return self.config.levels * self.config.features_per_level

    def forward(self, u: Tensor) -> Tensor:
        feats = []
        for res, size, table in zip(self.resolutions, self.sizes, self.tables):
            pos = u.to(table.dtype) * res
            base = pos.detach().floor().clamp(0, res - 1)
            frac = pos - base  # (N,3), carries the gradient w.r.t. u
            idx = base.long()[:, None, :] + self.corners  # (N,8,3) grid vertices in [0, res]
            if size == (res + 1) ** 3:
                flat = (idx[..., 0] * (res + 1) + idx[..., 1]) * (res + 1) + idx[..., 2]
            else:
                flat = idx[..., 0] * _HASH_PRIMES[0]
                flat = torch.bitwise_xor(flat, idx[..., 1] * _HASH_PRIMES[1])
                flat = torch.bitwise_xor(flat, idx[..., 2] * _HASH_PRIMES[2]) % size
            # index_select: its backward (index_add) sums duplicates in a fixed order on the CPU,
            # where advanced indexing's accumulating scatter does not (runs must repeat bit for bit)
            values = table.index_select(0, flat.reshape(-1)).view(*flat.shape, -1)  # (N,8,F)
            w = torch.stack(
                [1.0 - frac, frac], -1
            )  # (N,3,2): weights of the low/high corner per axis
            weights = (
                w[:, 0, :, None, None] * w[:, 1, None, :, None] * w[:, 2, None, None, :]
            ).reshape(-1, 8)
            feats.append((weights[..., None] * values).sum(1))
        return torch.cat(feats, -1)


class TcnnHashGridEncoding(nn.Module):
    """The same hash grid through tiny-cuda-nn (CUDA only); output cast to float32."""

    def __init__(self, config: HashGridConfig) -> None:
        super().__init__()
        import tinycudann as tcnn  # imported here: an optional backend

        self.config = config
        self.encoding = tcnn.Encoding(
            3,
            {
                "otype": "HashGrid",
                "n_levels": config.levels,
                "n_features_per_level": config.features_per_level,
                "log2_hashmap_size": config.log2_hashmap_size,
                "base_resolution": config.base_resolution,
                "per_level_scale": config.per_level_scale,
            },
        )

    @property
    def out_dim(self) -> int:
        return self.config.levels * self.config.features_per_level

    def forward(self, u: Tensor) -> Tensor:
        return self.encoding(u).float()


class FrequencyEncoding(nn.Module):
    """sin/cos positional encoding: u (N,3) in [0,1] → (N, 6·frequencies)."""

    def __init__(self, frequencies: int) -> None:
        super().__init__()
        self.register_buffer(
            "scales", (2.0 ** torch.arange(frequencies)) * math.pi, persistent=False
        )

    @property
    def out_dim(self) -> int:
        return 6 * self.scales.numel()

    def forward(self, u: Tensor) -> Tensor:
        x = (2.0 * u - 1.0)[..., None] * self.scales  # (N,3,K), x/R in [-1,1]
        return torch.cat([torch.sin(x), torch.cos(x)], -1).flatten(1)


def _tcnn_importable() -> bool:
    try:
        import tinycudann  # noqa: F401
    except ImportError:
        return False
    return True


def build_encoding(config: EncodingConfig) -> nn.Module:
    """The encoding module named by ``config`` (it has an ``out_dim`` property)."""
    if config.kind == "frequency":
        return FrequencyEncoding(config.frequencies)
    backend = config.backend
    if backend == "auto":
        backend = "tcnn" if torch.cuda.is_available() and _tcnn_importable() else "torch"
    if backend == "tcnn":
        if not _tcnn_importable():
            raise ConfigError(
                "encoding.backend=tcnn needs tiny-cuda-nn (pip install tinycudann); use torch or auto"
            )
        return TcnnHashGridEncoding(config.hashgrid)
    return HashGridEncoding(config.hashgrid)


# --------------------------------------------------------------------------- networks
@dataclass
class SDFNetworkConfig:
    """The SDF MLP and its geometric initialization."""

    hidden: int = param(64, ge=1)
    """Neurons per hidden layer."""
    layers: int = param(2, ge=1, le=16)
    """Hidden layers."""
    sphere_init_radius: float = param(0.5, gt=0)
    """The network starts as the signed distance of a sphere of this radius."""
    softplus_beta: float = param(100.0, gt=0)
    """Sharpness of the Softplus activations (smooth, so the eikonal term has second derivatives)."""


@dataclass
class ColorNetworkConfig:
    """The color MLP."""

    hidden: int = param(64, ge=1)
    """Neurons per hidden layer."""
    layers: int = param(1, ge=1, le=16)
    """Hidden layers."""


class SphereInitMLP(nn.Module):
    """An MLP whose output starts as ‖x‖ − r (NeuS geometric initialization).

    Input ``[x (3), features]``; first layer reads only x at initialization, hidden layers
    are N(0, √2/√d_out), the last layer N(√π/√d_in, 1e-4) with bias −r; weight
    normalization on every layer and Softplus(β) activations.
    """

    def __init__(self, in_dim: int, config: SDFNetworkConfig) -> None:
        super().__init__()
        dims = [in_dim] + [config.hidden] * config.layers + [1]
        layers = []
        for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:])):
            lin = nn.Linear(d_in, d_out)
            with torch.no_grad():
                if i == len(dims) - 2:
                    lin.weight.normal_(math.sqrt(math.pi) / math.sqrt(d_in), 1e-4)
                    lin.bias.fill_(-config.sphere_init_radius)
                elif i == 0:
                    lin.weight.zero_()
                    lin.weight[:, :3].normal_(0.0, math.sqrt(2.0) / math.sqrt(d_out))
                    lin.bias.zero_()
                else:
                    lin.weight.normal_(0.0, math.sqrt(2.0) / math.sqrt(d_out))
                    lin.bias.zero_()
            layers.append(nn.utils.parametrizations.weight_norm(lin))
        self.layers = nn.ModuleList(layers)
        self.activation = nn.Softplus(beta=config.softplus_beta)

    def forward(self, x: Tensor) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = self.activation(x)
        return x


def _mlp(in_dim: int, hidden: int, layers: int, out_dim: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    dims = [in_dim] + [hidden] * layers
    for d_in, d_out in zip(dims[:-1], dims[1:]):
        mods += [nn.Linear(d_in, d_out), nn.ReLU()]
    mods.append(nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*mods)


# --------------------------------------------------------------------------- NeuS
@dataclass
class NeuSRenderConfig:
    """Volume rendering of the fields."""

    bound_radius: float = param(1.0, gt=0)
    """The scene is the ball of this radius around the origin; rays are sampled on its chord."""
    num_samples: int = param(64, ge=2)
    """Samples per ray along the chord."""
    cos_anneal_end_steps: int = param(1000, ge=0)
    """Steps over which the NeuS cosine anneals to the true one (0: true cosine from the start)."""
    init_variance: float = 0.3
    """Initial v of the learned inverse standard deviation inv_s = exp(10·v)."""
    occupancy_resolution: int = param(32, ge=2, le=512)
    """Cells per side of the occupancy grid over the bounding cube."""
    occupancy_margin: float = param(4.0, ge=0)
    """A cell is occupied when |sdf| at its center is below half its diagonal plus this many
    1/inv_s (the width of the NeuS density): wide while the surface is blurry, tight once sharp."""
    occupancy_update_every: int = param(16, ge=1)
    """Training steps between occupancy grid updates."""
    chunk_rays: int = param(8192, ge=1)
    """Rays rendered at once outside training (bounds memory)."""
    train_chunk_rays: int = param(4096, ge=0)
    """In training, renders of more rays than this go in chunks of this many rays whose
    activations are recomputed in the backward pass (activation checkpointing) instead of
    kept: a sample with its eikonal graph holds about 10 KiB, so 4 views of 256² hold about
    70 GiB at once and about 2 GiB a chunk. 0: every ray at once, nothing recomputed."""


@dataclass
class NeuSConfig:
    """The NeuS model: encoding, SDF and color networks, renderer."""

    encoding: EncodingConfig = field(default_factory=EncodingConfig)
    """Point encoding shared by both networks."""
    sdf: SDFNetworkConfig = field(default_factory=SDFNetworkConfig)
    """The SDF MLP."""
    color: ColorNetworkConfig = field(default_factory=ColorNetworkConfig)
    """The color MLP."""
    render: NeuSRenderConfig = field(default_factory=NeuSRenderConfig)
    """Volume rendering."""


@dataclass
class RayRender:
    """What volume rendering gives per ray (or per pixel, with leading (B,H,W))."""

    rgb: Tensor
    """(..., 3) composited color over the background."""
    normal: Tensor
    """(..., 3) accumulated world-space normal (unnormalized; zero on empty rays)."""
    opacity: Tensor
    """(..., 1) accumulated weight Σ w in [0, 1]."""
    depth: Tensor
    """(..., 1) expected distance along the ray (0 on empty rays)."""
    eikonal: Tensor
    """Scalar mean((‖∇sdf‖ − 1)²) over the evaluated samples (0 when there were none)."""
    samples: int
    """Number of network evaluations (samples in occupied cells)."""


def camera_rays(cameras: Cameras) -> tuple[Tensor, Tensor]:
    """World-space ray origins and unit directions (B,H,W,3) through every pixel center."""
    h, w = cameras.resolution
    dev, dt = cameras.device, cameras.dtype
    rows = torch.arange(h, device=dev, dtype=dt) + 0.5
    cols = torch.arange(w, device=dev, dtype=dt) + 0.5
    v, u = torch.meshgrid(rows, cols, indexing="ij")
    fx, fy = cameras.focal[:, 0, None, None], cameras.focal[:, 1, None, None]
    cx, cy = cameras.principal[:, 0, None, None], cameras.principal[:, 1, None, None]
    x = (u - cx) / fx
    y = -(v - cy) / fy
    d_cam = torch.stack([x, y, -torch.ones_like(x)], -1)  # (B,H,W,3), camera looks down −Z
    rot = cameras.c2w[:, None, None, :3, :3]
    dirs = F.normalize((rot @ d_cam[..., None])[..., 0], dim=-1)
    origins = cameras.eye[:, None, None, :].expand_as(dirs)
    return origins, dirs


class NeuS(nn.Module):
    """SDF + color fields with NeuS volume rendering and an occupancy grid."""

    def __init__(self, config: NeuSConfig | None = None) -> None:
        super().__init__()
        self.config = config or NeuSConfig()
        cfg = self.config
        self.encoding = build_encoding(cfg.encoding)
        enc_dim = self.encoding.out_dim
        self.sdf_network = SphereInitMLP(3 + enc_dim, cfg.sdf)
        self.color_network = _mlp(enc_dim, cfg.color.hidden, cfg.color.layers, 3)
        self.variance = nn.Parameter(torch.tensor(float(cfg.render.init_variance)))
        res = cfg.render.occupancy_resolution
        self.register_buffer("occupancy", torch.ones(res, res, res, dtype=torch.bool))

    # ----------------------------------------------------------------- fields
    @property
    def radius(self) -> float:
        return self.config.render.bound_radius

    def encode(self, x: Tensor) -> Tensor:
        """x (N,3) world points → (N, E) features (points outside the bound are clamped)."""
        u = ((x / self.radius + 1.0) * 0.5).clamp(0.0, 1.0)
        return self.encoding(u)

    def sdf(self, x: Tensor, features: Tensor | None = None) -> Tensor:
        """Signed distance (N,) at world points x (N,3); negative inside."""
        features = self.encode(x) if features is None else features
        return self.sdf_network(torch.cat([x, features], -1))[:, 0]

    def color(self, x: Tensor, features: Tensor | None = None) -> Tensor:
        """RGB (N,3) in [0,1] at world points x (N,3)."""
        features = self.encode(x) if features is None else features
        return torch.sigmoid(self.color_network(features))

    def sdf_and_gradient(self, x: Tensor, create_graph: bool) -> tuple[Tensor, Tensor, Tensor]:
        """sdf (N,), ∇sdf (N,3) and the encoding (N,E) at x (N,3).

        ``create_graph`` keeps the gradient differentiable (training: eikonal, normals).
        """
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            features = self.encode(x)
            sdf = self.sdf(x, features)
            (grad,) = torch.autograd.grad(sdf.sum(), x, create_graph=create_graph)
        return sdf, grad, features

    def inv_s(self) -> Tensor:
        """The learned inverse standard deviation exp(10·v), clamped to [1e-6, 1e6]."""
        return torch.exp(10.0 * self.variance).clamp(1e-6, 1e6)

    # ----------------------------------------------------------------- occupancy
    def cell_centers(self) -> Tensor:
        """(R³,3) world positions of the occupancy cells' centers."""
        res = self.occupancy.shape[0]
        r = self.radius
        ticks = (
            torch.arange(res, device=self.variance.device, dtype=self.variance.dtype) + 0.5
        ) / res * 2 * r - r
        return torch.stack(torch.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).reshape(-1, 3)

    @torch.no_grad()
    def update_occupancy(self, chunk: int = 65536) -> None:
        """Mark the cells that can hold surface: |sdf(center)| < half diagonal + occupancy_margin / inv_s."""
        res = self.occupancy.shape[0]
        centers = self.cell_centers()
        sdf = torch.cat([self.sdf(c) for c in centers.split(chunk)])
        half_diagonal = math.sqrt(3.0) * self.radius / res
        band = half_diagonal + self.config.render.occupancy_margin / float(self.inv_s())
        self.occupancy.copy_((sdf.abs() < band).reshape(res, res, res))

    def occupied(self, x: Tensor) -> Tensor:
        """(N,) bool: whether world points x (N,3) lie in occupied cells of the bounding cube."""
        res = self.occupancy.shape[0]
        u = (x / self.radius + 1.0) * 0.5
        idx = (u * res).long()
        inside = ((idx >= 0) & (idx < res)).all(-1)
        idx = idx.clamp(0, res - 1)
        return inside & self.occupancy[idx[:, 0], idx[:, 1], idx[:, 2]]

    # ----------------------------------------------------------------- rendering
    def cos_anneal_ratio(self, step: int) -> float:
        end = self.config.render.cos_anneal_end_steps
        return 1.0 if end == 0 else min(1.0, step / end)

    def render_rays(
        self,
        origins: Tensor,
        dirs: Tensor,
        background: Tensor,
        *,
        step: int,
        generator: torch.Generator | None = None,
        jitter: Tensor | None = None,
    ) -> RayRender:
        """Volume-render rays ``origins``, ``dirs`` (R,3) over ``background`` (R,3) or (3,).

        In training (a ``generator``, or the ``jitter`` (R,N) in [0, 1) it would draw) the
        samples are jittered within their sections and the result keeps the graph for the
        eikonal term; otherwise the sections' midpoints are used.
        """
        cfg = self.config.render
        n = cfg.num_samples
        r_count = origins.shape[0]
        training = generator is not None or jitter is not None
        # chord of the bounding sphere: |o + t d|² = R²
        b = (origins * dirs).sum(-1)
        c = (origins * origins).sum(-1) - self.radius**2
        disc = b * b - c
        hit = disc > 0
        root = disc.clamp_min(0).sqrt()
        t0 = (-b - root).clamp_min(0.0)
        t1 = (-b + root).clamp_min(0.0)
        hit = hit & (t1 > t0)
        delta = (t1 - t0) / n  # (R,)
        if jitter is not None:
            jitter = jitter.to(origins)
        elif generator is not None:
            jitter = torch.rand(r_count, n, generator=generator, device=generator.device).to(
                origins
            )
        else:
            jitter = torch.full((r_count, n), 0.5, dtype=origins.dtype, device=origins.device)
        t = (
            t0[:, None]
            + (torch.arange(n, device=origins.device, dtype=origins.dtype) + jitter)
            * delta[:, None]
        )
        pts = origins[:, None, :] + t[..., None] * dirs[:, None, :]  # (R,N,3)
        flat = pts.reshape(-1, 3)
        valid = hit[:, None].expand(-1, n).reshape(-1) & self.occupied(flat)
        index = valid.nonzero()[:, 0]

        sdf = torch.zeros(r_count * n, dtype=origins.dtype, device=origins.device)
        grad = torch.zeros(r_count * n, 3, dtype=origins.dtype, device=origins.device)
        color = torch.zeros(r_count * n, 3, dtype=origins.dtype, device=origins.device)
        eikonal = torch.zeros((), dtype=origins.dtype, device=origins.device)
        if index.numel() > 0:
            s_v, g_v, f_v = self.sdf_and_gradient(flat[index], create_graph=training)
            c_v = self.color(flat[index], f_v)
            sdf = sdf.index_put((index,), s_v)
            grad = grad.index_put((index,), g_v)
            color = color.index_put((index,), c_v)
            eikonal = ((g_v.norm(dim=-1) - 1.0) ** 2).mean()
        sdf, grad, color = sdf.view(r_count, n), grad.view(r_count, n, 3), color.view(r_count, n, 3)
        valid = valid.view(r_count, n)

        ratio = self.cos_anneal_ratio(step)
        cos = (dirs[:, None, :] * grad).sum(-1)
        iter_cos = -(F.relu(-cos * 0.5 + 0.5) * (1.0 - ratio) + F.relu(-cos) * ratio)
        half = iter_cos * delta[:, None] * 0.5
        inv_s = self.inv_s()
        prev_cdf = torch.sigmoid((sdf - half) * inv_s)
        next_cdf = torch.sigmoid((sdf + half) * inv_s)
        alpha = ((prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)).clamp(0.0, 1.0)
        alpha = torch.where(valid, alpha, torch.zeros_like(alpha))
        transmittance = torch.cumprod(
            torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha + 1e-10], -1), -1
        )[:, :-1]
        weights = alpha * transmittance  # (R,N)
        opacity = weights.sum(-1, keepdim=True)
        normals = F.normalize(grad, dim=-1)
        bg = background.to(origins).expand(r_count, 3)
        rgb = (weights[..., None] * color).sum(1) + (1.0 - opacity) * bg
        return RayRender(
            rgb=rgb,
            normal=(weights[..., None] * normals).sum(1),
            opacity=opacity,
            depth=(weights * t).sum(-1, keepdim=True),
            eikonal=eikonal,
            samples=int(index.numel()),
        )

    def render(
        self,
        cameras: Cameras,
        background: Tensor,
        *,
        step: int = 0,
        generator: torch.Generator | None = None,
    ) -> RayRender:
        """Render every pixel of ``cameras``: rgb/normal (B,H,W,3), opacity/depth (B,H,W,1).

        ``background`` is (3,), (B,3) or (B,H,W,3). With a ``generator`` (training) the rays
        keep the graph: all at once up to ``train_chunk_rays``, else in checkpointed chunks
        (the same jitter, drawn once for all rays; activations recomputed in the backward
        pass). Without one rays are rendered in chunks of ``chunk_rays`` without a graph.
        """
        origins, dirs = camera_rays(cameras.to(dtype=self.variance.dtype))
        shape = origins.shape[:-1]
        bg = background.to(origins)
        bg = bg.reshape(-1, 1, 1, 3) if bg.ndim == 2 else bg
        bg = bg.expand(shape + (3,)).reshape(-1, 3)
        o, d = origins.reshape(-1, 3), dirs.reshape(-1, 3)
        train_chunk = self.config.render.train_chunk_rays
        if generator is not None and (train_chunk == 0 or o.shape[0] <= train_chunk):
            parts = [self.render_rays(o, d, bg, step=step, generator=generator)]
        elif generator is not None:
            parts = self._render_checkpointed(o, d, bg, step, generator, train_chunk)
        else:
            chunk = self.config.render.chunk_rays
            parts = [
                self.render_rays(o[i : i + chunk], d[i : i + chunk], bg[i : i + chunk], step=step)
                for i in range(0, o.shape[0], chunk)
            ]
        cat = lambda name: torch.cat([getattr(p, name) for p in parts]).reshape(shape + (-1,))  # noqa: E731
        samples = sum(p.samples for p in parts)
        eikonal = sum(p.eikonal * p.samples for p in parts) / max(samples, 1)
        return RayRender(cat("rgb"), cat("normal"), cat("opacity"), cat("depth"), eikonal, samples)

    def _render_checkpointed(
        self,
        origins: Tensor,
        dirs: Tensor,
        background: Tensor,
        step: int,
        generator: torch.Generator,
        chunk: int,
    ) -> list[RayRender]:
        """Training render of rays (R,3) in chunks whose activations are recomputed in backward.

        The jitter is drawn up front in one call, as the unchunked render draws it, so the
        recomputation sees the same samples and the generator advances the same way.
        """
        from torch.utils.checkpoint import checkpoint

        n = self.config.render.num_samples
        jitter = torch.rand(origins.shape[0], n, generator=generator, device=generator.device)

        def chunk_render(o: Tensor, d: Tensor, bg: Tensor, j: Tensor) -> tuple:
            out = self.render_rays(o, d, bg, step=step, jitter=j)
            return out.rgb, out.normal, out.opacity, out.depth, out.eikonal, out.samples

        parts = []
        for i in range(0, origins.shape[0], chunk):
            rows = slice(i, i + chunk)
            values = checkpoint(
                chunk_render,
                origins[rows],
                dirs[rows],
                background[rows],
                jitter[rows],
                use_reentrant=False,
            )
            parts.append(RayRender(*values))
        return parts
