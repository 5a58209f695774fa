"""The dynamic stage: animate a canonical textured mesh under a guidance.

Parameters per frame i (``deformation="jacobian"``, the method): Jacobian offsets ΔJ_i
(F,3,3), a rotation r_i (6D) and a translation t_i, held by a
:class:`~textmesh4d.geometry.jacobian_field.JacobianDeformationField`; the canonical
J^s stays fixed. The deformations share one interface
(:mod:`textmesh4d.dynamic.deformations`). Each step

1. draws its window of W consecutive frames (``window``, ``window_starts``, ``loop``;
   :mod:`textmesh4d.dynamic.windows`); W = L gives the whole clip every step;
2. draws the cameras: the guidance's proposal if it makes one (reference views), else
   ``views_per_step`` orbit cameras from the configured ranges;
3. integrates the window's frames at once, V_i = R_i(Poisson(V_s, F, J^s + ΔJ_i)) + t_i
   (one solve of W right-hand sides);
4. renders them from every camera as one batch of B·W images (texture fixed) and hands
   the (B,W,H,W,3) videos, with their frame indices, to the guidance;
5. adds the regularizers (DESIGN.md):
   ``L = L_guidance + λ1·L_G-SR + λ2·L_L-SR + λ3·L_smooth + λ4·L_dof``: G-SR and ARAP
   summed over the window's frames, the smoothness along the window's chain (its frames
   and their neighbours, frame L−1 → 0 with a loop) divided by the clip's pair count, the
   dof mean over the window's frames times W/L — each term the window's share of the
   whole clip's objective, equal to it when W = L;
6. back-propagates, and takes an Adam step unless a gradient holds NaN or Inf: then the
   step is skipped (counted in :attr:`DynamicResult.skipped_steps`) and no parameter or
   optimizer state changes. Frames outside the window get no gradient and Adam leaves
   them, their moments and step counts as they are (per-frame parameters,
   :mod:`textmesh4d.dynamic.deformations.base`).

``deformation="vertex"`` (Var-A of the ablation) replaces the field by free per-vertex
offsets (L,V,3), V_i = V_s + O_i, with the regularizers defined for it: L-SR (ARAP),
smoothness of the offsets ``1/(L−1) Σ_i ‖O_i − O_{i+1}‖₁/|V|`` and dof; G-SR needs
Jacobians and does not apply.

``deformation="rig"`` (Var-B) moves the canonical vertices through a rig of
``rig_handles`` rigid handles blended by skinning weights
(:class:`~textmesh4d.dynamic.rig.RigDeformation`): per frame and handle a rotation
(learning rate ``lr_rotations``) and a translation (``lr_translations``); the same L-SR,
smoothness (of the displacements V_i − V_s) and dof terms as Var-A, no G-SR.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor
from tqdm.auto import tqdm

from textmesh4d.config import param
from textmesh4d.dynamic.deformations import Deformation, LossTerm, build_deformation
from textmesh4d.dynamic.deformations.base import per_frame_optimizer_state
from textmesh4d.dynamic.rig import RigDeformation
from textmesh4d.dynamic.windows import (
    Window,
    WindowSampler,
    WindowStarts,
    check_window,
    resolve_window,
)
from textmesh4d.errors import ConfigError
from textmesh4d.geometry.jacobian_field import JacobianDeformationField
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.regularizers import ArapRegularizer, dof_loss
from textmesh4d.geometry.sampling import sample_surface
from textmesh4d.guidance.base import Guidance, GuidanceInput, GuidanceOutput
from textmesh4d.render import Cameras, RenderBuffers, render

log = logging.getLogger(__name__)

LOSS_TERMS = ("guidance", "gsr", "lsr", "smooth", "dof")
"""Names of the loss terms in :attr:`DynamicResult.history`, in the order of the sum."""


@dataclass
class DynamicStageConfig:
    """Settings of the dynamic stage (defaults: the paper's weights and optimizer)."""

    num_frames: int = param(12, ge=1)
    """Number of frames L of the animation."""
    window: int | None = param(None, ge=0)
    """Frames W each step deforms, renders and scores (a window of consecutive frames).
    None: the guidance's native frame count (``native_frames``; ZeroScope: 24), or L if
    that is smaller, or L for a guidance without one; 0: all L. At most L."""
    window_starts: WindowStarts = "random"
    """How each step's window start is drawn: ``random`` (shuffled epochs over every
    start) or ``stride`` (starts W−1 apart) (:mod:`textmesh4d.dynamic.windows`)."""
    loop: bool = False
    """The animation is a cycle: windows wrap mod L (the guidance sees frame L−1 → 0 as
    any other pair), the smoothness couples frame L−1 with frame 0, and the exports mark and
    play it as a loop. Needs L ≥ 3."""
    resolution: int = param(64, ge=8)
    """Render size (square, pixels) of every training view."""
    steps: int = param(300, ge=0)
    """Optimization steps."""
    views_per_step: int = param(2, ge=1)
    """Cameras B rendered per step (each renders the W frames of the step's window)."""
    elevation_range: tuple[float, float] = (0.0, 30.0)
    """Elevation range (degrees) of sampled orbit cameras (when the guidance proposes none)."""
    azimuth_range: tuple[float, float] = (-180.0, 180.0)
    """Azimuth range (degrees) of sampled orbit cameras."""
    distance_range: tuple[float, float] = (2.0, 2.5)
    """Distance range of sampled orbit cameras (scene units)."""
    fov_deg: float = param(40.0, gt=0, lt=180)
    """Vertical field of view of sampled orbit cameras, degrees."""
    deformation: Literal["jacobian", "vertex", "rig"] = "jacobian"
    """``jacobian``: per-face Jacobians + Poisson + rigid transform (the method);
    ``vertex``: free per-vertex offsets (Var-A); ``rig``: rigid handles blended by
    skinning weights (Var-B, :mod:`textmesh4d.dynamic.rig`)."""
    rig_handles: int = param(24, ge=1)
    """``deformation="rig"``: number K of handles, farthest-point sampled on the canonical
    mesh's vertices (at most the vertex count)."""
    rig_falloff: float = param(1.0, gt=0)
    """``deformation="rig"``: falloff of the heat-diffusion skinning weights, the diffusion
    length sqrt(t) in units of the handle spacing sqrt(area / K); larger blends more
    handles into each vertex (smoother, softer)."""
    rig_influences: int = param(4, ge=1)
    """``deformation="rig"``: nonzero skinning weights kept per vertex (the largest)."""
    lr_jacobians: float = param(0.01, gt=0)
    """Adam learning rate of the Jacobian offsets ΔJ_i."""
    lr_rotations: float = param(0.01, gt=0)
    """Adam learning rate of the per-frame rotations (6D)."""
    lr_translations: float = param(0.01, gt=0)
    """Adam learning rate of the per-frame translations."""
    lr_vertex_offsets: float = param(0.01, gt=0)
    """Adam learning rate of the per-vertex offsets (``deformation="vertex"``)."""
    lr_final_ratio: float = param(1.0, gt=0, le=1)
    """Every learning rate decays exponentially to this fraction of itself at the last
    step (1: constant, as in the paper)."""
    lambda_gsr: float = param(0.1, ge=0)
    """λ1: weight of the global semantic regularizer G-SR."""
    lambda_lsr: float = param(0.0001, ge=0)
    """λ2: weight of the local semantic regularizer L-SR (ARAP)."""
    lambda_smooth: float = param(0.1, ge=0)
    """λ3: weight of the temporal smoothness loss."""
    lambda_dof: float = param(0.1, ge=0)
    """λ4: weight of the displacement (dof) loss."""
    use_gsr: bool = True
    """Include G-SR (jacobian deformation only)."""
    use_lsr: bool = True
    """Include L-SR (ARAP)."""
    use_smooth: bool = True
    """Include the temporal smoothness loss."""
    use_dof: bool = True
    """Include the dof loss."""
    dof_samples: int = param(2048, ge=1)
    """Surface points sampled (once) for the dof loss."""
    shading: Literal["albedo", "lambert"] = "albedo"
    """Shading of the training renders (the texture is fixed either way)."""
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """RGB behind the object in training renders."""
    antialias: bool = True
    """Analytic antialiasing (silhouette gradients) in training renders."""
    seed: int = 0
    """Seed of camera draws and surface samples."""

    def check(self) -> None:
        for name in ("elevation_range", "azimuth_range", "distance_range"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ConfigError(f"{name}=({lo}, {hi}) is empty (low above high)")
        if self.distance_range[0] <= 0:
            raise ConfigError(f"distance_range must be positive, got {self.distance_range}")
        check_window(self.window or None, self.num_frames, self.loop)


@dataclass
class DynamicResult:
    """What :meth:`DynamicStage.run` produced."""

    frames: Tensor
    """(L,V,3) float32 vertex positions of every frame (detached)."""
    canonical: Tensor
    """(V,3) the canonical vertices V_s the frames deform."""
    field: JacobianDeformationField | None
    """The optimized Jacobian deformation field (``deformation="jacobian"``), else None."""
    vertex_offsets: Tensor | None
    """(L,V,3) the optimized offsets (``deformation="vertex"``), else None."""
    history: list[dict[str, float]] = field(default_factory=list)
    """Per step: each loss term (unweighted), ``total`` (weighted sum), ``skipped`` (0/1)."""
    skipped_steps: int = 0
    """Steps skipped because a gradient held NaN or Inf."""
    seconds: float = 0.0
    """Wall time of the optimization."""
    rig: RigDeformation | None = None
    """The optimized rig (``deformation="rig"``), else None."""
    window: int = 0
    """W, the frames of each step's window (L: every step saw the whole clip)."""


class DynamicStage:
    """Optimizes the motion of ``mesh`` under ``guidance`` (module docstring).

    Args:
        mesh: the canonical mesh (vertices V_s, faces, UVs + texture or vertex colors).
        guidance: any :class:`~textmesh4d.guidance.base.Guidance`; a video guidance gets
            the W frames of each step's window per camera, an image guidance gets them as
            W videos of one frame.
        config: stage settings.
        static_offsets: (F,3,3) canonical Jacobian offsets ΔJ_s from the static stage
            (frozen here); zeros (J^s = I on V_s) when None.
    """

    def __init__(
        self,
        mesh: Mesh,
        guidance: Guidance,
        config: DynamicStageConfig | None = None,
        *,
        static_offsets: Tensor | None = None,
    ) -> None:
        self.mesh = mesh
        self.guidance = guidance
        self.config = config or DynamicStageConfig()
        cfg = self.config
        cfg.check()
        self.window_size = resolve_window(
            cfg.window, cfg.num_frames, getattr(guidance, "native_frames", None)
        )
        """W, the frames of each step's window."""
        # its own generator: windows do not shift the camera and sample draws
        self.sampler = WindowSampler(
            cfg.num_frames, self.window_size, cfg.loop, cfg.window_starts, cfg.seed
        )
        # drawn on the CPU: the same seed gives the same cameras and samples on every device
        self.generator = torch.Generator().manual_seed(cfg.seed)
        # each step's images go into the memory of the last step's (CPU; no fresh pages)
        self.render_buffers = RenderBuffers()
        self.deformation: Deformation = build_deformation(mesh, cfg, static_offsets)
        self.canonical = self.deformation.canonical
        groups = self.deformation.param_groups()
        extra = list(guidance.parameters())
        self.parameters: list[Tensor] = [p for g in groups for p in g["params"]] + extra
        if extra:
            # a guidance's own trainable parts (e.g. VSD's LoRA) learn at the Jacobians' rate
            groups.append({"params": extra, "lr": cfg.lr_jacobians, "name": "guidance"})
        self.optimizer = torch.optim.Adam(groups)
        decay = cfg.lr_final_ratio ** (1.0 / max(cfg.steps - 1, 1))
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=decay)
        self.arap = ArapRegularizer(self.canonical, mesh.faces) if cfg.use_lsr else None
        self.dof_samples = (
            sample_surface(self.canonical, mesh.faces, cfg.dof_samples, self.generator)
            if cfg.use_dof
            else None
        )

    # ------------------------------------------------------------------ the deformation's parts
    @property
    def field(self) -> JacobianDeformationField | None:
        """The Jacobian deformation field (``deformation="jacobian"``), else None."""
        return getattr(self.deformation, "field", None)

    @property
    def vertex_offsets(self) -> Tensor | None:
        """(L,V,3) the current offsets (``deformation="vertex"``), else None."""
        return getattr(self.deformation, "vertex_offsets", None)

    @property
    def rig(self) -> RigDeformation | None:
        """The rig (``deformation="rig"``), else None."""
        return getattr(self.deformation, "rig", None)

    # ------------------------------------------------------------------ one step
    def frames(self, indices: Tensor | None = None) -> Tensor:
        """Current frames (W,V,3) of ``indices`` (all L when None), differentiable."""
        return self.deformation.frames(indices)

    def losses(self, step: int) -> tuple[list[LossTerm], dict[str, float]]:
        """The loss terms of ``step``'s window (those switched on) with their weights, and the guidance's logs.

        Draws the step's window from the sampler. Every term is the window's share of the
        whole clip's objective (module docstring).
        """
        cfg = self.config
        window = self.sampler.next()
        frames = self.frames(window.frames)
        guided = self._guidance_loss(frames, step, window)
        terms = [LossTerm("guidance", guided.loss, 1.0)]
        terms += self.deformation.extra_terms(window, frames)
        if cfg.use_smooth:
            smooth = self.deformation.smoothness(window, frames)
            terms.append(LossTerm("smooth", smooth, cfg.lambda_smooth))
        if self.arap is not None:
            terms.append(LossTerm("lsr", self.arap(frames), cfg.lambda_lsr))
        if self.dof_samples is not None:
            dof = dof_loss(frames, self.canonical, self.mesh.faces, *self.dof_samples)
            if window.size != window.num_frames:
                dof = dof * (window.size / window.num_frames)  # a mean over all L frames
            terms.append(LossTerm("dof", dof, cfg.lambda_dof))
        return terms, guided.logs

    def state_dict(self) -> dict:
        """The stage's trainable state: deformation parameters, optimizer, random generator, windows.

        With :meth:`load_state_dict` on a stage built the same way, the following steps
        repeat an uninterrupted run exactly (on the CPU, with a fixed thread count).
        """
        return {
            **self.deformation.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "window": self.sampler.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned (also a state saved before windows:
        its optimizer state is split per frame, and the windows start afresh)."""
        self.deformation.load_state_dict(state)
        self.optimizer.load_state_dict(
            per_frame_optimizer_state(state["optimizer"], self.optimizer)
        )
        self.generator.set_state(state["generator"])
        if "window" in state:
            self.sampler.load_state_dict(state["window"])

    def step(self, step: int) -> dict[str, float]:
        """One optimization step; returns the logged values (``skipped`` 1.0 when skipped)."""
        self.optimizer.zero_grad(set_to_none=True)
        terms, logs = self.losses(step)
        total = sum(term.weight * term.value for term in terms)
        finite = bool(torch.isfinite(total))
        if finite:
            total.backward()
            finite = all(
                p.grad is None or bool(torch.isfinite(p.grad).all()) for p in self.parameters
            )
        if finite:
            # frames outside the window have no gradient: Adam leaves them and their moments
            self.optimizer.step()
            self.scheduler.step()
        else:
            # leave parameters and Adam's moments exactly as they were
            self.optimizer.zero_grad(set_to_none=True)
        record = {term.name: float(term.value.detach()) for term in terms}
        record["total"] = float(total.detach())
        record["skipped"] = 0.0 if finite else 1.0
        record.update({f"guidance/{k}": float(v) for k, v in logs.items()})
        return record

    # ------------------------------------------------------------------ loop
    def run(self, progress: bool = True) -> DynamicResult:
        """Run ``config.steps`` steps (tqdm bar with the loss terms and ETA when ``progress``)."""
        cfg = self.config
        history: list[dict[str, float]] = []
        skipped = 0
        start = time.perf_counter()
        bar = tqdm(
            range(cfg.steps),
            desc=f"dynamic ({cfg.deformation})",
            disable=not progress,
            dynamic_ncols=True,
        )
        for step in bar:
            record = self.step(step)
            history.append(record)
            if record["skipped"]:
                skipped += 1
                log.warning("step %d: non-finite loss or gradient, step skipped", step)
            shown = {k: f"{record[k]:.3g}" for k in (*LOSS_TERMS, "total") if k in record}
            bar.set_postfix(shown | {"skipped": skipped}, refresh=False)
        bar.close()
        seconds = time.perf_counter() - start
        log.info("dynamic stage: %d steps in %.1f s, %d skipped", cfg.steps, seconds, skipped)
        with torch.no_grad():
            frames = self.frames().detach().to(torch.float32)
        offsets = None if self.vertex_offsets is None else self.vertex_offsets.detach().clone()
        return DynamicResult(
            frames,
            self.canonical,
            self.field,
            offsets,
            history,
            skipped,
            seconds,
            self.rig,
            self.window_size,
        )

    # ------------------------------------------------------------------ internals
    def _cameras(self, step: int) -> tuple[Cameras, Tensor | None]:
        cfg = self.config
        res = (cfg.resolution, cfg.resolution)
        proposal = self.guidance.propose_cameras(step, cfg.views_per_step, self.generator)
        if proposal is not None:
            return proposal.cameras.with_resolution(res).to(
                self.canonical.device
            ), proposal.view_ids
        cams = Cameras.sample_orbit(
            cfg.views_per_step,
            elevation_range=cfg.elevation_range,
            azimuth_range=cfg.azimuth_range,
            distance_range=cfg.distance_range,
            fov_range=(cfg.fov_deg, cfg.fov_deg),
            resolution=res,
            generator=self.generator,
            device=self.canonical.device,
        )
        return cams, None

    def _guidance_loss(self, frames: Tensor, step: int, window: Window) -> GuidanceOutput:
        """Render the window's ``frames (W,V,3)`` from this step's cameras and score them."""
        cfg = self.config
        cameras, view_ids = self._cameras(step)
        b, (length, v, _) = len(cameras), frames.shape
        # camera k renders the window's frames 0..W-1 as images k·W .. k·W+W-1
        batch = frames.unsqueeze(0).expand(b, length, v, 3).reshape(b * length, v, 3)
        mesh = self.mesh
        out = render(
            batch,
            mesh.faces,
            cameras.repeat_interleave(length),
            vertex_colors=mesh.vertex_colors,
            uvs=mesh.uvs,
            uv_faces=mesh.uv_faces,
            texture=mesh.texture,
            background=cfg.background,
            shading=cfg.shading,
            antialias=cfg.antialias,
            buffers=self.render_buffers,
        )
        h, w = out.rgb.shape[1:3]
        rgb = out.rgb.reshape(b, length, h, w, 3)
        alpha = out.alpha.reshape(b, length, h, w, 1)
        frame_ids = window.frames
        if self.guidance.modality == "image":
            # an image guidance scores each frame as its own L = 1 video
            rgb, alpha = rgb.reshape(b * length, 1, h, w, 3), alpha.reshape(b * length, 1, h, w, 1)
            cameras = cameras.repeat_interleave(length)
            view_ids = None if view_ids is None else view_ids.repeat_interleave(length)
            frame_ids = None
        return self.guidance(
            GuidanceInput(
                rgb, cameras, step, cfg.steps, alpha=alpha, view_ids=view_ids, frame_ids=frame_ids
            )
        )
