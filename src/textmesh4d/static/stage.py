"""The static stage: text → canonical textured mesh M_s = (V_s, F, UV, texture).

Four phases, run in order and resumable between any two steps:

1. ``neus`` — NeuS optimized by the combined score distillation
   ``λ3D·(multi-view guidance) + λ2D·(single-image guidance) + λ_eik·eikonal``
   (λ3D, λ2D = 0.7, 0.3), from orbit views sampled each step (or the views a guidance
   proposes, e.g. reference images);
2. ``extract`` — marching cubes on the SDF's zero level set, cleaned and decimated → M_0;
3. ``refine`` — static Jacobian offsets ``J^s = I + ΔJ_s`` through the Poisson solve, the
   color network inherited and looked up at the rasterized surface, loss
   ``λ3D·SDS-3D + λ2D·SDS-2D + λ0·L_dof`` (λ3D, λ2D = 0.5, 0.5);
4. ``texture`` — a UV atlas and the color field baked into a texture image.

All randomness of the stage comes from its seed: the initial weights, and one CPU
generator (views, backgrounds, ray jitter, surface samples) that is part of its state, so
a stage restored with :meth:`StaticStage.load_state_dict` continues exactly where the
saved one stopped, on any device. A guidance's own state (its generator, VSD's LoRA) is
its holder's to save.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor
from tqdm.auto import tqdm

from textmesh4d.config import param
from textmesh4d.errors import ConfigError
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.regularizers import dof_loss
from textmesh4d.geometry.sampling import sample_surface
from textmesh4d.guidance.base import Guidance, GuidanceInput
from textmesh4d.render.camera import Cameras
from textmesh4d.static.marching_cubes import ExtractionReport, MarchingCubesConfig, extract_mesh
from textmesh4d.static.neus import NeuS, NeuSConfig
from textmesh4d.static.refine import JacobianRefiner, RefineConfig, render_color_field
from textmesh4d.static.texture import TextureConfig, bake_texture, uv_atlas

log = logging.getLogger(__name__)

PHASES = ("neus", "extract", "refine", "texture", "done")
"""The stage's phases in order; ``done`` holds the result."""


@dataclass
class ViewSamplingConfig:
    """The views rendered at each optimization step (when no guidance proposes its own)."""

    views: int = param(4, ge=1)
    """Views per step; multi-view guidance scores them as one object (4 for MVDream)."""
    resolution: int = param(64, ge=8, le=1024)
    """Render height and width in pixels (a guidance that proposes its views, as MVDream does,
    sets its own)."""
    elevation_range: tuple[float, float] = (0.0, 30.0)
    """Elevation in degrees, drawn uniformly."""
    distance_range: tuple[float, float] = (2.0, 2.5)
    """Camera distance from the origin, drawn uniformly."""
    fov_range: tuple[float, float] = (40.0, 40.0)
    """Vertical field of view in degrees, drawn uniformly."""
    background: Literal["random", "white", "black"] = "random"
    """Background behind the object: a random solid color per view, or white, or black."""

    def check(self) -> None:
        for name in ("elevation_range", "distance_range", "fov_range"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ConfigError(f"{name}=({lo}, {hi}) must have low <= high")
        if self.distance_range[0] <= 0 or not 0 < self.fov_range[0] <= self.fov_range[1] < 180:
            raise ConfigError("distance_range must be positive and fov_range inside (0, 180)")


@dataclass
class NeuSOptimConfig:
    """Optimization of the NeuS fields."""

    steps: int = param(10000, ge=0)
    """Optimization steps."""
    lr_encoding: float = param(0.01, gt=0)
    """Adam learning rate of the encoding (hash tables)."""
    lr_network: float = param(1e-3, gt=0)
    """Adam learning rate of the MLPs and the variance."""
    lr_guidance: float = param(1e-4, gt=0)
    """Adam learning rate of parameters a guidance trains alongside (VSD's LoRA)."""
    lambda_3d: float = param(0.7, ge=0)
    """Weight of the multi-view (3-D aware) score distillation."""
    lambda_2d: float = param(0.3, ge=0)
    """Weight of the single-image score distillation."""
    lambda_eikonal: float = param(10.0, ge=0)
    """Weight of the eikonal loss mean((‖∇sdf‖ − 1)²)."""


@dataclass
class StaticStageConfig:
    """Everything the static stage does, phase by phase."""

    neus: NeuSConfig = field(default_factory=NeuSConfig)
    """The NeuS model."""
    optim: NeuSOptimConfig = field(default_factory=NeuSOptimConfig)
    """Its optimization."""
    views: ViewSamplingConfig = field(default_factory=ViewSamplingConfig)
    """Views rendered per step (NeuS and refinement)."""
    marching_cubes: MarchingCubesConfig = field(default_factory=MarchingCubesConfig)
    """Isosurface extraction."""
    refine: RefineConfig = field(default_factory=RefineConfig)
    """Jacobian refinement."""
    texture: TextureConfig = field(default_factory=TextureConfig)
    """UV atlas and texture bake."""


@dataclass
class StaticResult:
    """The canonical mesh and how it was made."""

    mesh: Mesh
    """V_s (refined vertices), F, UVs and the baked texture."""
    rest_vertices: Tensor
    """(V,3) V_0, the marching-cubes vertices the refinement started from."""
    static_jacobians: Tensor
    """(F,3,3) J^s = I + ΔJ_s."""
    extraction: ExtractionReport
    """What marching cubes and clean-up did."""
    history: dict[str, list[float]]
    """Loss curves by name (``neus/loss``, ``refine/dof``, ...), one value per step."""


class StaticStage:
    """Runs the static stage; see the module docstring.

    ``guidance_3d`` / ``guidance_2d`` are weighted by λ3D / λ2D of the running phase; either
    may be None (its term is left out). ``hook(stage)`` is called after every step and at
    every phase change (checkpoints, previews).
    """

    def __init__(
        self,
        config: StaticStageConfig,
        guidance_3d: Guidance | None = None,
        guidance_2d: Guidance | None = None,
        *,
        device: torch.device | str = "cpu",
        seed: int = 0,
        progress: bool = True,
    ) -> None:
        self.config = config
        self.guidances = [g for g in (guidance_3d, guidance_2d) if g is not None]
        self.guidance_3d, self.guidance_2d = guidance_3d, guidance_2d
        self.device = torch.device(device)
        self.progress = progress
        # drawn on the CPU: the same seed gives the same views and samples on every device
        self.generator = torch.Generator().manual_seed(seed)
        # the initial weights follow the stage's seed (on the CPU), not the caller's RNG
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.neus = NeuS(config.neus).to(self.device)
        self.optimizer = torch.optim.Adam(self._neus_param_groups(), betas=(0.9, 0.99), eps=1e-15)
        self.phase = "neus"
        self.step = 0
        self.history: dict[str, list[float]] = {}
        self.refiner: JacobianRefiner | None = None
        self.refine_optimizer: torch.optim.Optimizer | None = None
        self.extraction: ExtractionReport | None = None
        self.dof_samples: tuple[Tensor, Tensor] | None = None
        self.result: StaticResult | None = None

    # ----------------------------------------------------------------- set-up
    def _guidance_params(self) -> list[Tensor]:
        return [p for g in self.guidances for p in g.parameters()]

    def _neus_param_groups(self) -> list[dict]:
        o = self.config.optim
        n = self.neus
        nets = list(n.sdf_network.parameters()) + list(n.color_network.parameters()) + [n.variance]
        groups = [
            {"params": list(n.encoding.parameters()), "lr": o.lr_encoding},
            {"params": nets, "lr": o.lr_network},
        ]
        if self._guidance_params():
            groups.append({"params": self._guidance_params(), "lr": o.lr_guidance})
        return groups

    def _make_refiner(self, rest: Tensor, faces: Tensor) -> None:
        cfg = self.config.refine
        self.refiner = JacobianRefiner(rest, faces)
        groups = [{"params": [self.refiner.offsets], "lr": cfg.lr}]
        if cfg.color_lr > 0:
            groups.append(
                {"params": list(self.neus.color_network.parameters()), "lr": cfg.color_lr}
            )
        if self._guidance_params():
            groups.append({"params": self._guidance_params(), "lr": self.config.optim.lr_guidance})
        self.refine_optimizer = torch.optim.Adam(groups)

    # ----------------------------------------------------------------- views
    def sample_views(self, batch: int) -> Cameras:
        """``batch`` orbit cameras with evenly spaced azimuths (random start) and random elevation, distance, fov."""
        v = self.config.views
        g = self.generator

        def draw(lo: float, hi: float, n: int = batch) -> Tensor:
            return lo + (hi - lo) * torch.rand(n, generator=g)

        azimuth = (torch.rand(1, generator=g) + torch.arange(batch)) / batch * 360.0 - 180.0
        cameras = Cameras.orbit(
            draw(*v.elevation_range),
            azimuth,
            draw(*v.distance_range),
            draw(*v.fov_range),
            (v.resolution, v.resolution),
        )
        return cameras.to(self.device)

    def background(self, batch: int) -> Tensor:
        """(B,3) background colors of this step."""
        kind = self.config.views.background
        if kind == "random":
            return torch.rand(batch, 3, generator=self.generator).to(self.device)
        value = 1.0 if kind == "white" else 0.0
        return torch.full((batch, 3), value, device=self.device)

    def _views(self, step: int) -> tuple[Cameras, Tensor | None]:
        batch = self.config.views.views
        for g in self.guidances:
            proposal = g.propose_cameras(step, batch, self.generator)
            if proposal is not None:
                return proposal.cameras.to(self.device), proposal.view_ids
        return self.sample_views(batch), None

    def _guidance_loss(
        self,
        rgb: Tensor,
        alpha: Tensor,
        cams: Cameras,
        view_ids,
        step: int,
        steps: int,
        weights: tuple[float, float],
    ) -> tuple[Tensor, dict[str, float]]:
        inputs = GuidanceInput(
            rgb[:, None], cams, step, steps, alpha=alpha[:, None], view_ids=view_ids
        )
        total = rgb.new_zeros(())
        logs: dict[str, float] = {}
        for name, guidance, weight in (
            ("3d", self.guidance_3d, weights[0]),
            ("2d", self.guidance_2d, weights[1]),
        ):
            if guidance is None or weight == 0:
                continue
            out = guidance(inputs)
            total = total + weight * out.loss
            logs[f"guidance_{name}"] = float(out.loss.detach())
        return total, logs

    def _record(self, phase: str, logs: dict[str, float]) -> None:
        for key, value in logs.items():
            self.history.setdefault(f"{phase}/{key}", []).append(value)

    # ----------------------------------------------------------------- phases
    def neus_step(self) -> dict[str, float]:
        """One NeuS optimization step (the occupancy grid is refreshed on schedule first)."""
        o = self.config.optim
        step = self.step
        if step % self.config.neus.render.occupancy_update_every == 0:
            self.neus.update_occupancy()
        cams, view_ids = self._views(step)
        bg = self.background(len(cams))
        out = self.neus.render(cams, bg, step=step, generator=self.generator)
        loss, logs = self._guidance_loss(
            out.rgb, out.opacity, cams, view_ids, step, o.steps, (o.lambda_3d, o.lambda_2d)
        )
        loss = loss + o.lambda_eikonal * out.eikonal
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        logs.update(
            loss=float(loss.detach()),
            eikonal=float(out.eikonal.detach()),
            inv_s=float(self.neus.inv_s().detach()),
        )
        return logs

    def extract(self) -> None:
        """Marching cubes on the current SDF; sets up the refinement."""
        with torch.no_grad():
            rest, faces, self.extraction = extract_mesh(
                self.neus.sdf, self.neus.radius, self.config.marching_cubes, device=self.device
            )
        report = self.extraction
        log.info(
            "marching cubes: %d vertices, %d faces (%d components found, %d kept)",
            len(rest),
            len(faces),
            report.components_found,
            report.components_kept,
        )
        self._make_refiner(rest, faces)
        count = self.config.refine.dof_samples
        face, bary = sample_surface(rest.cpu(), faces.cpu(), count, generator=self.generator)
        self.dof_samples = (face.to(self.device), bary.to(self.device))

    def refine_step(self) -> dict[str, float]:
        """One refinement step of ΔJ_s (and the color network when its learning rate is set)."""
        cfg = self.config.refine
        assert (
            self.refiner is not None
            and self.refine_optimizer is not None
            and self.dof_samples is not None
        )
        step = self.step
        # camera proposals count NeuS and refinement steps as one sequence (MVDream's
        # render resolution grows with it)
        cams, view_ids = self._views(self.config.optim.steps + step)
        bg = self.background(len(cams))
        vertices = self.refiner.vertices()
        out = render_color_field(
            vertices, self.refiner.faces, cams, self.neus, bg, topology=self.refiner.topology
        )
        loss, logs = self._guidance_loss(
            out.rgb, out.alpha, cams, view_ids, step, cfg.steps, (cfg.lambda_3d, cfg.lambda_2d)
        )
        dof = dof_loss(vertices, self.refiner.rest_vertices, self.refiner.faces, *self.dof_samples)
        loss = loss + cfg.lambda_dof * dof
        self.refine_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.refine_optimizer.step()
        logs.update(loss=float(loss.detach()), dof=float(dof.detach()))
        return logs

    def bake(self) -> StaticResult:
        """UV atlas and texture of the refined mesh; the stage's result."""
        assert self.refiner is not None and self.extraction is not None
        with torch.no_grad():
            vertices = self.refiner.vertices().detach()
            jacobians = self.refiner.static_jacobians().detach()
        faces = self.refiner.faces
        uvs, uv_faces = uv_atlas(vertices, faces, self.config.texture)
        with torch.no_grad():
            texture, _ = bake_texture(
                vertices, faces, uvs, uv_faces, self.neus.color, self.config.texture
            )
        mesh = Mesh(vertices.float(), faces, uvs=uvs, uv_faces=uv_faces, texture=texture)
        return StaticResult(
            mesh, self.refiner.rest_vertices.clone(), jacobians, self.extraction, self.history
        )

    def run(self, hook: Callable[[StaticStage], None] | None = None) -> StaticResult:
        """Run (or continue) every phase; returns the result."""
        hook = hook or (lambda stage: None)
        if self.phase == "neus":
            self._loop("neus", self.config.optim.steps, self.neus_step, hook)
            self._advance("extract", hook)
        if self.phase == "extract":
            self.extract()
            self._advance("refine", hook)
        if self.phase == "refine":
            self._loop("refine", self.config.refine.steps, self.refine_step, hook)
            self._advance("texture", hook)
        if self.phase == "texture":
            self.result = self.bake()
            self._advance("done", hook)
        assert self.result is not None
        return self.result

    def _advance(self, phase: str, hook: Callable[[StaticStage], None]) -> None:
        self.phase, self.step = phase, 0
        hook(self)

    def _loop(self, phase: str, steps: int, step_fn: Callable[[], dict[str, float]], hook) -> None:
        names = {"neus": "static: NeuS", "refine": "static: refine"}
        with tqdm(
            total=steps,
            initial=self.step,
            desc=names[phase],
            disable=not self.progress,
            leave=False,
        ) as bar:
            while self.step < steps:
                logs = step_fn()
                self._record(phase, logs)
                self.step += 1
                bar.set_postfix(loss=f"{logs['loss']:.4g}", refresh=False)
                bar.update(1)
                hook(self)

    # ----------------------------------------------------------------- previews
    @torch.no_grad()
    def preview(self, cameras: Cameras, background: Tensor | None = None) -> Tensor:
        """RGB (B,H,W,3) of the current state from ``cameras`` (NeuS before extraction, the mesh after)."""
        bg = torch.ones(3, device=self.device) if background is None else background.to(self.device)
        cameras = cameras.to(self.device)
        if self.refiner is None:
            return self.neus.render(
                cameras, bg, step=self.config.neus.render.cos_anneal_end_steps
            ).rgb
        vertices = self.refiner.vertices()
        return render_color_field(
            vertices, self.refiner.faces, cameras, self.neus, bg, topology=self.refiner.topology
        ).rgb

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Everything needed to continue: tensors, optimizer states, generator, phase and step."""
        state = {
            "phase": self.phase,
            "step": self.step,
            "generator": self.generator.get_state(),
            "neus": self.neus.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "history": {k: list(v) for k, v in self.history.items()},
        }
        if self.refiner is not None:
            assert (
                self.refine_optimizer is not None
                and self.dof_samples is not None
                and self.extraction is not None
            )
            state["refine"] = {
                "rest_vertices": self.refiner.rest_vertices,
                "faces": self.refiner.faces,
                "offsets": self.refiner.offsets.detach(),
                "optimizer": self.refine_optimizer.state_dict(),
                "dof_face": self.dof_samples[0],
                "dof_bary": self.dof_samples[1],
                "extraction": dataclasses.asdict(self.extraction),
            }
        if self.result is not None:
            m = self.result.mesh
            state["result"] = {"uvs": m.uvs, "uv_faces": m.uv_faces, "texture": m.texture}
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore a state from :meth:`state_dict` (of a stage built with the same config)."""
        self.phase, self.step = str(state["phase"]), int(state["step"])
        self.generator.set_state(state["generator"])
        self.neus.load_state_dict(state["neus"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.history = {k: list(v) for k, v in state["history"].items()}
        if "refine" in state:
            r = state["refine"]
            self._make_refiner(r["rest_vertices"].to(self.device), r["faces"].to(self.device))
            assert self.refiner is not None and self.refine_optimizer is not None
            with torch.no_grad():
                self.refiner.offsets.copy_(r["offsets"])
            self.refine_optimizer.load_state_dict(r["optimizer"])
            self.dof_samples = (r["dof_face"].to(self.device), r["dof_bary"].to(self.device))
            self.extraction = ExtractionReport(**r["extraction"])
        if "result" in state:
            assert self.refiner is not None and self.extraction is not None
            res = state["result"]
            with torch.no_grad():
                vertices = self.refiner.vertices().detach()
                jacobians = self.refiner.static_jacobians().detach()
            mesh = Mesh(
                vertices.float(),
                self.refiner.faces,
                uvs=res["uvs"].to(self.device),
                uv_faces=res["uv_faces"].to(self.device),
                texture=res["texture"].to(self.device),
            )
            self.result = StaticResult(
                mesh, self.refiner.rest_vertices.clone(), jacobians, self.extraction, self.history
            )
