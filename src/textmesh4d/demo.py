"""The offline jobs: ``textmesh4d demo`` (a built-in scene) and ``textmesh4d fit`` (user data).

Both fit the motion of a canonical textured mesh to reference videos with the dynamic
stage and write a run directory:

    RUN/
      config.json         the resolved config the job ran with
      metrics.json        geometry metrics (against the ground truth for the demo), wall time,
                          settings, the final loss terms
      run.log             the job's log
      animation.glb       the 4D mesh (morph-target animation), plus .usd and the OBJ frames
                          when requested, or OBJ frames alone when the exporters cannot load
      animation.mp4/.gif  an orbiting preview (the loop played ``preview_loops`` times)
      animation_sheet.png frames × views contact sheet
      canonical.obj       the canonical mesh (with .mtl and texture)      [demo]
      reference/          the reference views the fit used: the input format of ``fit``  [demo]

``demo``: build the scene (:func:`~textmesh4d.dynamic.scenes.load_scene`), render its
ground-truth frames from the scene's reference views, fit them, compare with the truth.
``fit MESH REFERENCE_DIR``: load the mesh and the reference folder (format in
:mod:`textmesh4d.guidance.reference`) and fit them. The mesh and cameras are moved
together into the unit box (a similarity leaves the images unchanged), so learning rates
and regularizer weights mean the same for any units; exports return to the user's units.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from textmesh4d.config import param, to_dict
from textmesh4d.dynamic.scenes import SceneName, load_scene
from textmesh4d.dynamic.stage import DynamicResult, DynamicStage, DynamicStageConfig
from textmesh4d.errors import ReferenceDataError, RunInterrupted, is_interrupt
from textmesh4d.geometry.mesh import Mesh, Normalization, load_mesh, save_obj
from textmesh4d.geometry.metrics import (
    LOOP_CLOSURE_MIN_FRAMES,
    MetricsConfig,
    loop_closure,
    sequence_metrics,
)
from textmesh4d.guidance.reference import ReferenceGuidance, ReferenceGuidanceConfig
from textmesh4d.render.camera import Cameras
from textmesh4d.rundir import RunDirectory

log = logging.getLogger(__name__)

ANIMATION_STEM = "animation"
"""File stem of the exports in a run directory."""


def _demo_stage() -> DynamicStageConfig:
    return DynamicStageConfig(num_frames=12, resolution=64, steps=300, views_per_step=2)


@dataclass
class ExportSettings:
    """What a job writes besides its config and metrics."""

    formats: tuple[str, ...] = ("glb", "usd", "mp4", "gif", "png")
    """Export formats (see :mod:`textmesh4d.export`): glb, usd, obj, mp4, gif, png, the
    rigs glb-skinned, usd-skel (skinning decomposition with the default RigConfig), and
    fbx, abc (written by Blender)."""
    fps: float = param(12.0, gt=0)
    """Playback rate of the animation, frames per second."""
    preview_loops: int = param(3, ge=1)
    """How many times the MP4/GIF preview plays the loop during its one camera turn."""
    preview_resolution: int = param(256, ge=16)
    """Size (pixels) of the MP4/GIF preview and contact sheet images."""
    blender: str = ""
    """Blender for the ``fbx``/``abc`` formats: an executable or a Python that imports bpy
    ("": $TEXTMESH4D_BLENDER, else the sidecar of `textmesh4d blender install`)."""

    def check(self) -> None:
        from textmesh4d.export.convert import check_formats

        check_formats(self.formats, self.blender)


@dataclass
class DemoConfig:
    """The ``demo`` job: fit a built-in scene's motion from its rendered reference views."""

    scene: SceneName = "flag"
    """Built-in scene (flag, tube, flapping)."""
    reference_resolution: int = param(96, ge=8)
    """Size (pixels) of the rendered reference views."""
    stage: DynamicStageConfig = field(default_factory=_demo_stage)
    """The dynamic stage (frames, steps, resolution, weights...)."""
    guidance: ReferenceGuidanceConfig = field(default_factory=ReferenceGuidanceConfig)
    """How renders are compared with the reference views."""
    export: ExportSettings = field(default_factory=ExportSettings)
    """Exports and previews."""
    metric_samples: int = param(20000, ge=100)
    """Surface samples per frame for the Chamfer distance."""


@dataclass
class FitConfig:
    """The ``fit`` job: fit a user's mesh to a folder of reference views."""

    stage: DynamicStageConfig = field(default_factory=_demo_stage)
    """The dynamic stage; its number of frames is taken from the reference folder."""
    guidance: ReferenceGuidanceConfig = field(default_factory=ReferenceGuidanceConfig)
    """How renders are compared with the reference views."""
    export: ExportSettings = field(default_factory=ExportSettings)
    """Exports and previews."""
    metric_samples: int = param(20000, ge=100)
    """Surface samples per frame for metrics that sample the surface."""


@dataclass
class JobResult:
    """What a demo or fit job produced."""

    run: RunDirectory
    """The run directory."""
    metrics: dict[str, Any]
    """The contents of metrics.json."""
    outputs: dict[str, Path]
    """Written files by format (glb, usd, obj, mp4, gif, png)."""
    result: DynamicResult
    """The dynamic stage's result (frames, parameters, loss history)."""


def run_demo(
    config: DemoConfig, out: str | Path, *, force: bool = False, progress: bool = True
) -> JobResult:
    """Run the demo job into run directory ``out`` (refused if non-empty, unless ``force``)."""
    start = time.perf_counter()
    run = RunDirectory(out, force=force)
    run.save_config(config)
    with run.logging(), _interrupt_starts_over(run, "demo"):
        cfg = config.stage
        scene = load_scene(config.scene, cfg.num_frames)
        mesh = scene.mesh
        log.info(
            "scene %s: %d vertices, %d faces, %d frames",
            scene.name,
            mesh.num_vertices,
            mesh.num_faces,
            cfg.num_frames,
        )
        cameras = scene.cameras(config.reference_resolution)
        guidance = ReferenceGuidance.from_sequence(
            scene.gt_frames, mesh.faces, cameras, uvs=mesh.uvs, uv_faces=mesh.uv_faces,
            texture=mesh.texture, vertex_colors=mesh.vertex_colors, shading=cfg.shading, config=config.guidance,
        )  # fmt: skip
        guidance.save(run.path_for("reference"), force=force)
        save_obj(mesh, run.path_for("canonical.obj"), force=force)
        stage_cfg = dataclasses.replace(cfg, background=config.guidance.background)
        result = DynamicStage(mesh, guidance, stage_cfg).run(progress=progress)
        outputs = _export(run, mesh, result.frames, config.export, force, progress, cfg.loop)
        metrics_cfg = MetricsConfig(num_samples=config.metric_samples)
        fitted = sequence_metrics(
            result.frames, mesh.vertices, mesh.faces, scene.gt_frames, config=metrics_cfg
        )
        static = mesh.vertices.expand(cfg.num_frames, -1, -1)
        still = sequence_metrics(
            static, mesh.vertices, mesh.faces, scene.gt_frames, config=metrics_cfg
        )
        metrics = {
            "job": "demo",
            "scene": scene.name,
            "description": scene.description,
            **_summary(result, time.perf_counter() - start, stage_cfg, guidance),
            "chamfer_mean": fitted["chamfer_mean"],
            "vertex_error_mean": fitted["vertex_error_mean"],
            "static_chamfer_mean": still["chamfer_mean"],
            "static_vertex_error_mean": still["vertex_error_mean"],
            "geometry": fitted,
            **_loop_figures(result.frames, scene.gt_frames),
            "outputs": {k: str(v.relative_to(run.path)) for k, v in outputs.items()},
        }
        run.write_metrics(metrics)
        log.info(
            "chamfer %.3g (static mesh: %.3g), %.1f s",
            fitted["chamfer_mean"],
            still["chamfer_mean"],
            metrics["wall_seconds"],
        )
    return JobResult(run, metrics, outputs, result)


def run_fit(
    mesh_path: str | Path,
    reference_dir: str | Path,
    config: FitConfig,
    out: str | Path,
    *,
    force: bool = False,
    progress: bool = True,
    expected_frames: int | None = None,
) -> JobResult:
    """Fit ``mesh_path``'s motion to the reference folder ``reference_dir`` into run directory ``out``.

    ``expected_frames``: the frame count the caller asked for (``--seconds``); a
    ReferenceDataError when the folder holds another.
    """
    start = time.perf_counter()
    mesh = load_mesh(mesh_path, normalize=True)
    guidance = ReferenceGuidance.from_folder(reference_dir, config.guidance)
    guidance = ReferenceGuidance(
        guidance.targets,
        _normalized_cameras(guidance.cameras, mesh.normalization),
        guidance.alpha,
        guidance.config,
    )
    _check_visible(mesh, guidance.cameras)
    if expected_frames is not None and expected_frames != guidance.num_frames:
        raise ReferenceDataError(
            f"the reference folder holds {guidance.num_frames} frames, not the {expected_frames} "
            "asked for (--seconds x --fps)"
        )
    stage_cfg = dataclasses.replace(
        config.stage, num_frames=guidance.num_frames, background=config.guidance.background
    )
    stage_cfg.check()  # the window and loop against the folder's frame count, before any work
    run = RunDirectory(out, force=force)
    run.save_config(dataclasses.replace(config, stage=stage_cfg))
    with run.logging(), _interrupt_starts_over(run, "fit"):
        log.info(
            "fit %s to %s: %d views × %d frames",
            mesh_path,
            reference_dir,
            guidance.num_views,
            guidance.num_frames,
        )
        result = DynamicStage(mesh, guidance, stage_cfg).run(progress=progress)
        outputs = _export(run, mesh, result.frames, config.export, force, progress, stage_cfg.loop)
        metrics_cfg = MetricsConfig(num_samples=config.metric_samples)
        geometry = sequence_metrics(result.frames, mesh.vertices, mesh.faces, config=metrics_cfg)
        metrics = {
            "job": "fit",
            "mesh": str(mesh_path),
            "reference": str(reference_dir),
            **_summary(result, time.perf_counter() - start, stage_cfg, guidance),
            "geometry": geometry,
            **_loop_figures(result.frames),
            "outputs": {k: str(v.relative_to(run.path)) for k, v in outputs.items()},
        }
        run.write_metrics(metrics)
    return JobResult(run, metrics, outputs, result)


@contextlib.contextmanager
def _interrupt_starts_over(run: RunDirectory, command: str):
    """Ctrl-C (also inside a compiled kernel) as the RunInterrupted line that says how to go on:
    these jobs keep no checkpoints, so the same command starts the folder over."""
    try:
        yield
    except (KeyboardInterrupt, SystemError) as exc:
        if not is_interrupt(exc):
            raise
        log.info("interrupted")
        raise RunInterrupted(
            f"{command} interrupted; it keeps no checkpoints: run the same command with "
            f"--out {run.path} --force to start it over"
        ) from None


def viewing_hint(job: JobResult) -> str:
    """The lines a command prints at the end: where the run is and how to look at it."""
    lines = [f"run directory: {job.run.path}"]
    if "glb" in job.outputs:
        lines.append(f"view it:       textmesh4d view {job.outputs['glb']}")
    for fmt in ("mp4", "gif"):
        if fmt in job.outputs:
            lines.append(f"preview:       {job.outputs[fmt]}")
            break
    if "chamfer_mean" in job.metrics:
        lines.append(
            f"chamfer to ground truth: {job.metrics['chamfer_mean']:.3g} "
            f"(the unmoved mesh: {job.metrics['static_chamfer_mean']:.3g}); "
            f"{job.metrics['wall_seconds']:.0f} s"
        )
    return "\n".join(lines)


# ----------------------------------------------------------------------------- internals


def _summary(
    result: DynamicResult, seconds: float, cfg: DynamicStageConfig, guidance: ReferenceGuidance
) -> dict:
    last = result.history[-1] if result.history else {}
    return {
        "wall_seconds": seconds,
        "stage_seconds": result.seconds,
        "steps": cfg.steps,
        "skipped_steps": result.skipped_steps,
        "num_frames": cfg.num_frames,
        "window": result.window,
        "loop": cfg.loop,
        "resolution": cfg.resolution,
        "views_per_step": cfg.views_per_step,
        "deformation": cfg.deformation,
        "threads": torch.get_num_threads(),
        "final_losses": {k: v for k, v in last.items() if k != "skipped"},
        "guidance": guidance.describe(),
        "stage": to_dict(cfg),
    }


def _export(
    run: RunDirectory,
    mesh: Mesh,
    frames: torch.Tensor,
    settings: ExportSettings,
    force: bool,
    progress: bool = True,
    loop: bool = False,
) -> dict[str, Path]:
    """Write the animation (and previews); OBJ frames alone when the exporters cannot load."""
    try:
        from textmesh4d.export import MeshSequence, PreviewConfig, write_all
    except ImportError as exc:  # a broken optional dependency (e.g. usd-core) must not lose the fit
        warnings.warn(f"exporters unavailable ({exc}); writing OBJ frames only", stacklevel=2)
        return {"obj": _write_obj_frames(run, mesh, frames, force)}
    sequence = MeshSequence(mesh, frames, fps=settings.fps, loop=loop)
    preview = PreviewConfig(resolution=settings.preview_resolution, progress=progress)
    videos = [f for f in settings.formats if f in ("mp4", "gif")]
    assets = [f for f in settings.formats if f not in videos]
    try:
        outputs = write_all(
            sequence,
            run.path,
            formats=assets,
            force=force,
            stem=ANIMATION_STEM,
            preview=preview,
            blender=settings.blender or None,
        )
        if videos:
            # the preview plays the loop several times while the camera turns once
            looped = MeshSequence(
                mesh, frames.repeat(settings.preview_loops, 1, 1), fps=settings.fps, loop=loop
            )
            outputs |= write_all(
                looped, run.path, formats=videos, force=force, stem=ANIMATION_STEM, preview=preview
            )
    except ImportError as exc:
        warnings.warn(f"exporters unavailable ({exc}); writing OBJ frames only", stacklevel=2)
        return {"obj": _write_obj_frames(run, mesh, frames, force)}
    log.info("wrote %s", ", ".join(str(p.name) for p in outputs.values()))
    return outputs


def _loop_figures(frames: torch.Tensor, gt_frames: torch.Tensor | None = None) -> dict:
    """metrics.json's ``loop_closure`` (and the ground truth's); none for under 3 frames."""
    if frames.shape[0] < LOOP_CLOSURE_MIN_FRAMES:
        return {}
    out = {"loop_closure": loop_closure(frames)}
    if gt_frames is not None:
        out["gt_loop_closure"] = loop_closure(gt_frames)
    return out


def _write_obj_frames(run: RunDirectory, mesh: Mesh, frames: torch.Tensor, force: bool) -> Path:
    """Frames as OBJ files ``animation_obj/frame_0000.obj``... through the mesh writer."""
    for i, frame in enumerate(frames):
        positions = frame if mesh.normalization is None else mesh.normalization.undo(frame)
        path = run.path_for(f"{ANIMATION_STEM}_obj/frame_{i:04d}.obj")
        save_obj(
            dataclasses.replace(mesh, vertices=positions, normalization=None), path, force=force
        )
    return path.parent


def _normalized_cameras(cameras: Cameras, norm: Normalization | None) -> Cameras:
    """``cameras`` in the normalized units of a mesh: ``x' = (x − offset)·scale`` (images unchanged)."""
    if norm is None:
        return cameras
    c2w = cameras.c2w.clone()
    c2w[:, :3, 3] = (c2w[:, :3, 3] - norm.offset.to(c2w)) * norm.scale
    return Cameras(
        c2w,
        cameras.focal,
        cameras.principal,
        cameras.resolution,
        cameras.near * norm.scale,
        cameras.far * norm.scale,
    )


def _check_visible(mesh: Mesh, cameras: Cameras) -> None:
    """Every camera must see the mesh's center in front of it, or the cameras do not belong to the mesh."""
    center = ((mesh.vertices.min(0).values + mesh.vertices.max(0).values) / 2)[None]
    uv, depth = cameras.project(center)
    h, w = cameras.resolution
    inside = (
        (depth[:, 0] > 0)
        & (uv[:, 0, 0] >= 0)
        & (uv[:, 0, 0] <= w)
        & (uv[:, 0, 1] >= 0)
        & (uv[:, 0, 1] <= h)
    )
    if not bool(inside.all()):
        bad = int(torch.nonzero(~inside)[0])
        raise ReferenceDataError(
            f"camera {bad} of the reference folder does not see the mesh (its center is outside the image); "
            "cameras and mesh must be in the same units and frame"
        )
