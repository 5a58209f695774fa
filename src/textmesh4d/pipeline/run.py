"""One run of the pipeline in its run directory: the stages in order, previews, exports, metrics.

:func:`generate` starts a new run directory, :func:`resume` continues one from its last
checkpoint; both execute a :class:`_Run`, which builds the priors (the static ones first,
released before the video prior is built), runs the static stage (or loads the user's mesh
for ``animate``), the dynamic stage and the exports, writing checkpoints, previews,
progress.json and metrics.json on the way.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import random
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from textmesh4d.config import load_config, to_dict, validate
from textmesh4d.dynamic.stage import DynamicStage, DynamicStageConfig
from textmesh4d.errors import (
    ConfigError,
    RunInterrupted,
    StorageError,
    TextMesh4DError,
    is_interrupt,
)
from textmesh4d.fileio import write_with
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.guidance.base import Guidance
from textmesh4d.memory import PhaseMemory
from textmesh4d.pipeline.clip_run import ClipRunner
from textmesh4d.pipeline.config import PipelineConfig
from textmesh4d.pipeline.state import (
    CHECKPOINT_NAME,
    STAGES,
    guidance_state,
    load_guidance_state,
    read_checkpoint,
    rng_state,
    set_rng_state,
)
from textmesh4d.progress import RunProgress
from textmesh4d.render.camera import Cameras
from textmesh4d.rundir import RunDirectory
from textmesh4d.static.stage import StaticStage

log = logging.getLogger("textmesh4d.pipeline")

RESULT_NAME = "result.safetensors"
"""Path of the exact result tensors inside a run directory."""


@dataclass
class RunResult:
    """What a finished run produced."""

    run_dir: Path
    """The run directory."""
    mesh: Mesh
    """The canonical mesh the frames deform (V_s, F, UVs and texture or colors)."""
    frames: torch.Tensor
    """(L,V,3) the animation."""
    exports: dict[str, Path]
    """Format → written path."""
    metrics: dict[str, Any]
    """What metrics.json holds."""
    clips: dict[str, torch.Tensor] = field(default_factory=dict)
    """Clip name → (L,V,3) frames, for a run with several clips (``frames`` is the first's)."""


def _peak_memory(device: torch.device) -> dict[str, int]:
    out = {"cpu_max_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}
    if device.type == "cuda":
        out["cuda_max_allocated_bytes"] = int(torch.cuda.max_memory_allocated(device))
    return out


def _curves(history: list[dict[str, float]]) -> dict[str, list[float]]:
    keys: list[str] = []
    for record in history:
        keys += [k for k in record if k not in keys]
    return {k: [r.get(k, float("nan")) for r in history] for k in keys}


def _save_png(path: Path, images: torch.Tensor) -> None:
    """Write (N,H,W,3) images side by side as one PNG, atomically."""
    from PIL import Image

    row = torch.cat(list(images.detach().clamp(0, 1).cpu()), dim=1)
    data = (row.numpy() * 255.0 + 0.5).astype(np.uint8)
    write_with(path, lambda tmp: Image.fromarray(data).save(tmp, format="PNG"))


def _turntable(views: int, resolution: int, device: torch.device, distance: float = 2.4) -> Cameras:
    azimuth = torch.arange(views, dtype=torch.float32) * (360.0 / views)
    return Cameras.orbit(15.0, azimuth, distance, 40.0, (resolution, resolution)).to(device)


class _Run:
    """One execution of a run directory's config, fresh or from its checkpoint."""

    def __init__(self, config: PipelineConfig, run: RunDirectory, *, progress: bool) -> None:
        self.config = config
        self.run = run
        self.progress = progress
        name = config.device
        self.device = torch.device(
            ("cuda" if torch.cuda.is_available() else "cpu") if name == "auto" else name
        )
        self.timings: dict[str, float] = {}
        self.stage_name = "dynamic" if config.from_mesh else "static"
        self.static: StaticStage | None = None
        self.dynamic: DynamicStage | None = None
        self.dynamic_step = 0
        self.dynamic_history: list[dict[str, float]] = []
        self.frames: torch.Tensor | None = None
        self.exports: dict[str, Path] = {}
        self._inputs: tuple[Mesh, torch.Tensor | None, Mesh] | None = None
        self.saved_rng: dict | None = None
        """Random states of a checkpoint, set where its loop resumes."""
        self.saved_dynamic: dict | None = None
        """The dynamic stage's part of a checkpoint, loaded once the stage is built."""
        self.threads_at_start = torch.get_num_threads()
        self.threads = self.threads_at_start
        self._mark = time.perf_counter()
        self.memory = PhaseMemory(self.device)
        """Peak memory of each phase (metrics.json: peak_memory.phases)."""
        self.saved_video_state: dict = {}
        """The video guidance's part of a checkpoint, loaded once that guidance is built."""
        self.live = RunProgress(run.path)
        """progress.json after every step, and the stop request (textmesh4d/progress.py)."""
        self.clip_runner = ClipRunner(self) if config.clips else None
        """The clips of a run with several (:mod:`textmesh4d.pipeline.clip_run`)."""

    # ----------------------------------------------------------------- building
    def build(self) -> None:
        from textmesh4d.guidance.registry import build_guidance

        cfg = self.config
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)  # noqa: NPY002
        random.seed(cfg.seed)
        p = cfg.priors
        self.guidance_3d = self.guidance_2d = None
        if not cfg.from_mesh:
            self.guidance_3d = build_guidance(p.mvdream, cfg.prompt, device=self.device)
            self.guidance_2d = build_guidance(p.static_2d_config, cfg.prompt, device=self.device)
        # the video prior is built by build_video, once the static priors are released
        self.guidance_video: Guidance | None = None
        if p.uses_random_weights:
            log.warning(
                "the priors of preset %s have RANDOM weights (%s): outputs show the plumbing only",
                p.name,
                ", ".join(p.weight_sources),
            )
        if not cfg.from_mesh:
            self.static = StaticStage(
                cfg.static,
                self.guidance_3d,
                self.guidance_2d,
                device=self.device,
                seed=cfg.seed,
                progress=self.progress,
            )

    def guidances(self) -> dict[str, Guidance | None]:
        return {"3d": self.guidance_3d, "2d": self.guidance_2d, "video": self.guidance_video}

    def release_static_priors(self) -> None:
        """Drop the static stage's priors (their weights; the stage keeps its own state)."""
        if self.static is not None:
            self.static.guidances = []
            self.static.guidance_3d = self.static.guidance_2d = None
        self.guidance_3d = self.guidance_2d = None
        gc.collect()
        if self.device.type == "cuda":
            torch.cuda.empty_cache()

    def build_video(self) -> None:
        """Release the static priors, then build the video prior (and load its saved state)."""
        from textmesh4d.guidance.registry import build_guidance

        self.release_static_priors()
        cfg = self.config
        if self.clip_runner is not None:  # one guidance per clip, the weights loaded once
            self.guidance_video = self.clip_runner.build_video()
        else:
            self.guidance_video = build_guidance(cfg.priors.video, cfg.prompt, device=self.device)
        load_guidance_state(self.guidance_video, self.saved_video_state)
        self.saved_video_state = {}

    def start_threads(self) -> None:
        """Fix torch's CPU thread count for the run (restored by :meth:`execute`)."""
        self.threads = self.config.threads or self.threads_at_start
        torch.set_num_threads(self.threads)

    # ----------------------------------------------------------------- checkpoints
    def _tick(self) -> None:
        self._tick_as(self.stage_name)

    def _tick_as(self, name: str) -> None:
        now = time.perf_counter()
        self.timings[name] = self.timings.get(name, 0.0) + now - self._mark
        self._mark = now

    def enter(self, stage: str) -> None:
        """Book the time so far to the stage that ends, then move on to ``stage``."""
        self._tick()
        self.stage_name = stage

    def checkpoint(self) -> None:
        self._tick()
        state: dict[str, Any] = {
            "version": 1,
            "stage": self.stage_name,
            "timings": dict(self.timings),
            "rng": rng_state(),
            "guidances": {k: guidance_state(g) for k, g in self.guidances().items()},
        }
        if self.static is not None:
            state["static"] = self.static.state_dict()
        if self.dynamic is not None:
            state["dynamic"] = self._dynamic_state()
        if self.frames is not None:
            state["frames"] = self.frames
        if self.clip_runner is not None:
            state["clips"] = self.clip_runner.state()
        write_with(
            self.run.path_for(CHECKPOINT_NAME),
            lambda tmp: torch.save(state, tmp),
            needed=_tensor_bytes(state),
        )
        self.write_metrics(final=False)

    def restore(self, state: dict) -> None:
        """Load a checkpoint into the freshly built run (random states are set by the loops)."""
        if state.get("version") != 1 or state.get("stage") not in STAGES:
            raise TextMesh4DError(
                f"{self.run.path / CHECKPOINT_NAME} is not a checkpoint of this version"
            )
        self.stage_name = str(state["stage"])
        self.timings = {k: float(v) for k, v in state["timings"].items()}
        self.saved_rng = state["rng"]
        for key, guidance in self.guidances().items():
            load_guidance_state(guidance, state["guidances"].get(key, {}))
        self.saved_video_state = state["guidances"].get("video", {})
        if self.static is not None and "static" in state:
            self.static.load_state_dict(state["static"])
        self.saved_dynamic = state.get("dynamic")
        if self.saved_dynamic is not None:  # its curves, even where the stage will not run again
            self.dynamic_history = list(self.saved_dynamic["history"])
        self.frames = state.get("frames")
        if self.clip_runner is not None:
            self.clip_runner.load_state(state.get("clips"))
        log.info("resuming at stage %s", self.stage_name)

    def _resume_rng(self) -> None:
        # set once, right where the interrupted loop stood, after everything is rebuilt
        if self.saved_rng is not None:
            set_rng_state(self.saved_rng)
            self.saved_rng = None

    def _dynamic_state(self) -> dict:
        assert self.dynamic is not None
        return {
            "step": self.dynamic_step,
            "stage": self.dynamic.state_dict(),
            "history": list(self.dynamic_history),
        }

    def _load_dynamic_state(self, state: dict) -> None:
        assert self.dynamic is not None
        self.dynamic_step = int(state["step"])
        self.dynamic.load_state_dict(state["stage"])
        self.dynamic_history = list(state["history"])

    # ----------------------------------------------------------------- progress
    def report(self, phase: str, step: int, total: int, losses: dict[str, float]) -> None:
        """Rewrite progress.json; on a stop request write a checkpoint and raise RunStopped."""
        elapsed = sum(self.timings.values()) + time.perf_counter() - self._mark
        self.live.report(self.stage_name, phase, step, total, losses, elapsed)
        if self.live.stop_requested() and self.stage_name in ("static", "dynamic"):
            from textmesh4d.errors import RunStopped

            self.checkpoint()
            where = self.stage_name if phase == self.stage_name else f"{self.stage_name} {phase}"
            log.info("stopped on request at %s step %d", where, step)
            raise RunStopped(
                f"stopped at {where} step {step}/{total} with a checkpoint; "
                f"continue with: textmesh4d generate --resume {self.run.path}"
            )

    def _static_report(self, stage: StaticStage) -> None:
        total = {"neus": self.config.static.optim.steps, "refine": self.config.static.refine.steps}
        prefix = f"{stage.phase}/"
        losses = {
            k[len(prefix) :]: v[-1] for k, v in stage.history.items() if k.startswith(prefix) and v
        }
        self.report(stage.phase, stage.step, total.get(stage.phase, 0), losses)

    # ----------------------------------------------------------------- stages
    def static_hook(self, stage: StaticStage) -> None:
        self._static_hook(stage)
        self._static_report(stage)

    def _static_hook(self, stage: StaticStage) -> None:
        c = self.config.checkpoints
        if stage.phase in ("neus", "refine") and stage.step > 0:
            if c.preview_every and stage.step % c.preview_every == 0:
                cams = _turntable(4, c.preview_resolution, self.device)
                _save_png(
                    self.run.path_for(f"previews/static_{stage.phase}_{stage.step:06d}.png"),
                    stage.preview(cams),
                )
            if stage.step % c.every == 0:
                self.checkpoint()
        else:  # a phase change
            if stage.phase == "done":
                self.memory.stop()
            else:
                self.memory.start(f"static/{stage.phase}")
            self.checkpoint()

    def run_static(self) -> None:
        assert self.static is not None
        self._resume_rng()
        self.memory.start(f"static/{self.static.phase}")
        self.static.run(self.static_hook)
        self.enter("dynamic")
        self.checkpoint()

    def dynamic_inputs(self) -> tuple[Mesh, torch.Tensor | None, Mesh]:
        """(mesh handed to the dynamic stage, its static offsets ΔJ_s, canonical mesh for export)."""
        if self._inputs is None:
            self._inputs = self._make_dynamic_inputs()
        return self._inputs

    def _make_dynamic_inputs(self) -> tuple[Mesh, torch.Tensor | None, Mesh]:
        if self.config.from_mesh:
            mesh = load_user_mesh(self.config.from_mesh).to(self.device)
            return mesh, None, mesh
        assert self.static is not None and self.static.result is not None
        res = self.static.result
        m = res.mesh
        rest = Mesh(res.rest_vertices, m.faces, uvs=m.uvs, uv_faces=m.uv_faces, texture=m.texture)
        eye = torch.eye(3, dtype=res.static_jacobians.dtype, device=res.static_jacobians.device)
        return rest, res.static_jacobians - eye, m

    def run_dynamic(self) -> None:
        if self.clip_runner is not None:
            self.clip_runner.run_dynamic()
            return
        self.memory.start("dynamic/build")
        self.build_video()
        self.frames = self.dynamic_clip(self.config.dynamic)
        self.enter("export")
        self.checkpoint()

    def dynamic_clip(self, dynamic: DynamicStageConfig, clip: str | None = None) -> torch.Tensor:
        """One dynamic stage with ``dynamic``'s settings and the video guidance built; its
        (L,V,3) frames (a saved state of the stage is continued). A ``clip`` is named in
        progress.json and the progress bar (``clip walk``) and in its previews' names."""
        cfg = self.config
        phase = "dynamic" if clip is None else f"clip {clip}"
        self.memory.start("dynamic")
        mesh, offsets, _ = self.dynamic_inputs()
        self.dynamic = DynamicStage(mesh, self.guidance_video, dynamic, static_offsets=offsets)
        if self.saved_dynamic is not None:
            self._load_dynamic_state(self.saved_dynamic)
            self.saved_dynamic = None
        self._resume_rng()
        steps = dynamic.steps
        c = cfg.checkpoints
        with tqdm(
            total=steps,
            initial=self.dynamic_step,
            desc=phase,
            disable=not self.progress,
            leave=False,
        ) as bar:
            while self.dynamic_step < steps:
                record = self.dynamic.step(self.dynamic_step)
                self.dynamic_history.append(record)
                self.dynamic_step += 1
                bar.set_postfix(loss=f"{record['total']:.4g}", refresh=False)
                bar.update(1)
                if c.preview_every and self.dynamic_step % c.preview_every == 0:
                    self.preview_dynamic(clip)
                if self.dynamic_step % c.every == 0:
                    self.checkpoint()
                self.report(phase, self.dynamic_step, steps, record)
        with torch.no_grad():
            return self.dynamic.frames().detach().float()

    @torch.no_grad()
    def preview_dynamic(self, clip: str | None = None) -> None:
        from textmesh4d.render import render

        assert self.dynamic is not None
        frames = self.dynamic.frames().detach()
        pick = torch.linspace(0, frames.shape[0] - 1, min(4, frames.shape[0])).round().long()
        m = self.dynamic.mesh
        cams = _turntable(
            1, self.config.checkpoints.preview_resolution, self.device
        ).repeat_interleave(len(pick))
        out = render(
            frames[pick],
            m.faces,
            cams,
            vertex_colors=m.vertex_colors,
            uvs=m.uvs,
            uv_faces=m.uv_faces,
            texture=m.texture,
        )
        stem = "dynamic" if clip is None else f"dynamic_{clip}"
        _save_png(self.run.path_for(f"previews/{stem}_{self.dynamic_step:06d}.png"), out.rgb)

    def run_export(self) -> dict[str, Path]:
        from safetensors.torch import save_file

        from textmesh4d.export import MeshSequence, write_all

        assert self.frames is not None
        _, _, canonical = self.dynamic_inputs()
        seq = MeshSequence(
            canonical.to("cpu"),
            self.frames.cpu(),
            fps=self.config.export.fps,
            loop=self.config.dynamic.loop,
        )
        tensors = {
            "canonical_vertices": canonical.vertices,
            "faces": canonical.faces,
            "frames": self.frames,
        }
        for name in ("uvs", "uv_faces", "texture", "vertex_colors"):
            if getattr(canonical, name) is not None:
                tensors[name] = getattr(canonical, name)
        animation = seq
        if self.clip_runner is not None:
            animation = self.clip_runner.animation(canonical, seq.fps)
            tensors |= self.clip_runner.tensors()
        tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
        write_with(self.run.path_for(RESULT_NAME), lambda tmp: save_file(tensors, str(tmp)))
        if self.static is not None:
            still = MeshSequence(
                canonical.to("cpu"), canonical.vertices[None].cpu(), fps=self.config.export.fps
            )
            write_all(still, self.run.path, formats=("glb",), force=True, stem="canonical")
        # the run directory is this run's own: exports left by an interrupted attempt are replaced
        paths = write_all(
            animation,
            self.run.path,
            formats=self.config.export.formats,
            force=True,
            preview=self.config.export.preview,
            rig=self.config.export.rig,
            blender=self.config.export.blender or None,
        )
        self.exports = paths
        return paths

    # ----------------------------------------------------------------- metrics
    def write_metrics(self, final: bool) -> dict[str, Any]:
        cfg = self.config
        metrics: dict[str, Any] = {
            "prompt": cfg.prompt,
            "preset": cfg.preset,
            "seed": cfg.seed,
            "device": str(self.device),
            "finished": final,
            "stage": self.stage_name,
            "priors": cfg.priors.describe(),
            "wall_time_seconds": dict(self.timings),
            "peak_memory": _peak_memory(self.device),
        }
        curves: dict[str, list[float]] = {}
        if self.static is not None:
            curves.update({f"static/{k}": v for k, v in self.static.history.items()})
            if self.static.extraction is not None:
                metrics["marching_cubes"] = to_dict(self.static.extraction)
        curves.update({f"dynamic/{k}": v for k, v in _curves(self.dynamic_history).items()})
        if self.clip_runner is not None:  # finished clips: dynamic/<clip>/<loss>
            for name, history in self.clip_runner.histories.items():
                curves.update({f"dynamic/{name}/{k}": v for k, v in _curves(history).items()})
        metrics["loss_curves"] = curves
        if final:
            metrics.update(self.final_metrics())
        metrics["peak_memory"]["cpu_max_rss_bytes"] = self.memory.process_peak_bytes()
        metrics["peak_memory"]["phases"] = dict(self.memory.phases)
        self.run.write_metrics(metrics)
        return metrics

    def final_metrics(self) -> dict[str, Any]:
        from textmesh4d.geometry.metrics import motion_figures

        assert self.frames is not None
        _, _, canonical = self.dynamic_inputs()
        exports = {k: str(v.relative_to(self.run.path)) for k, v in self.exports.items()}
        if self.clip_runner is not None:
            # the run's frames are its first clip's: their figures are that clip's
            clips = self.clip_runner.metrics(canonical)
            figures = clips[self.clip_runner.clips[0].name]
        else:
            rest, faces = canonical.vertices.detach().cpu(), canonical.faces.cpu()
            figures = motion_figures(self.frames.cpu(), rest, faces)
        out: dict[str, Any] = {"geometry": figures["geometry"], "exports": exports}
        if "loop_closure" in figures:
            out["loop_closure"] = figures["loop_closure"]
        if self.clip_runner is not None:
            out["clips"] = clips
        self.memory.start("evaluation")
        out["clip"] = self.clip_score(canonical)
        self.memory.stop()
        return out

    @torch.no_grad()
    def clip_score(self, canonical: Mesh) -> dict[str, Any]:
        from textmesh4d.errors import ModelNotAvailableError
        from textmesh4d.guidance.clip_score import CLIPScorer
        from textmesh4d.render import render

        e = self.config.evaluation
        if not e.clip_score:
            return {"clip_score": None, "reason": "switched off (evaluation.clip_score=false)"}
        try:
            scorer = CLIPScorer.load(e.clip)
        except ModelNotAvailableError as exc:
            return {"clip_score": None, "reason": str(exc)}
        assert self.frames is not None
        frames = self.frames.to(self.device)
        cams = _turntable(e.views, e.resolution, self.device)
        views = []
        for v in range(e.views):
            out = render(
                frames,
                canonical.faces,
                cams[v].repeat_interleave(len(frames)),
                vertex_colors=canonical.vertex_colors,
                uvs=canonical.uvs,
                uv_faces=canonical.uv_faces,
                texture=canonical.texture,
            )
            views.append(out.rgb)
        return scorer.score_run(torch.stack(views), self.config.prompt)

    # ----------------------------------------------------------------- driver
    def execute(self, checkpoint: dict | None) -> RunResult:
        try:
            return self._execute(checkpoint)
        except StorageError as exc:  # the seam's line, and how to go on
            with contextlib.suppress(TextMesh4DError):  # progress.json may not fit either
                self.live.mark("failed")
            raise StorageError(
                f"{exc}; once it can be written, continue with: "
                f"textmesh4d generate --resume {self.run.path}"
            ) from None
        except (KeyboardInterrupt, SystemError) as exc:
            if not is_interrupt(exc):
                raise
            raise self.interrupted() from None
        finally:
            torch.set_num_threads(self.threads_at_start)

    def interrupted(self) -> RunInterrupted:
        """progress.json says ``interrupted`` where the run stood; the error says how to go on."""
        with contextlib.suppress(TextMesh4DError):  # a full disk must not hide the interrupt
            self.live.mark("interrupted")
        last = self.live.last or {}
        where = f"{last.get('stage', self.stage_name)}"
        if last.get("phase") not in (None, last.get("stage")):
            where += f" {last['phase']}"
        if last.get("total"):
            where += f" step {last['step']}/{last['total']}"
        return RunInterrupted(
            f"interrupted at {where}; continue from its last checkpoint with: "
            f"textmesh4d generate --resume {self.run.path}"
        )

    def _execute(self, checkpoint: dict | None) -> RunResult:
        with self.run.logging():
            check_priors(self.config)
            self.live.clear_stop()
            self.start_threads()
            self.memory.start("setup")
            self.build()
            self._tick_as("setup")
            if checkpoint is not None:
                setup = self.timings.get("setup", 0.0)
                self.restore(checkpoint)
                self.timings["setup"] = self.timings.get("setup", 0.0) + setup
            else:
                self.checkpoint()
            if self.stage_name == "static":
                self.run_static()
            if self.stage_name == "dynamic":
                self.run_dynamic()
            if self.stage_name in ("export", "done"):
                self.report("export", 0, 0, {})
                self.memory.start("export")
                exports = self.run_export()
                self.enter("done")
                self.checkpoint()  # a resume of a finished run only writes the exports again
                metrics = self.write_metrics(final=True)
                elapsed = sum(self.timings.values())
                self.live.report("done", "done", 0, 0, {}, elapsed, state="done")
            _, _, canonical = self.dynamic_inputs()
            log.info("run finished: %s", self.run.path)
            assert self.frames is not None
            clips = {} if self.clip_runner is None else dict(self.clip_runner.frames)
            return RunResult(self.run.path, canonical, self.frames, exports, metrics, clips)


def _tensor_bytes(obj: Any) -> int:
    """Bytes of the tensors in a nested checkpoint state (what torch.save writes, about)."""
    if isinstance(obj, torch.Tensor):
        return obj.element_size() * obj.nelement()
    if isinstance(obj, dict):
        return sum(_tensor_bytes(v) for v in obj.values())
    if isinstance(obj, list | tuple):
        return sum(_tensor_bytes(v) for v in obj)
    return 0


def check_priors(config: PipelineConfig) -> None:
    """The priors' clear ModelNotAvailableError for missing weights, before any work."""
    from textmesh4d.guidance.registry import check_models

    p = config.priors
    check_models(*([p.video] if config.from_mesh else [p.mvdream, p.static_2d_config, p.video]))


def load_user_mesh(path: str | Path) -> Mesh:
    """A user's mesh for the dynamic stage: normalized into the unit box, material kept.

    Its texture (with UVs) if it has one, else its vertex colors, else none (the renderer's
    neutral gray). Exports undo the normalization.
    """
    from textmesh4d.geometry.mesh import load_mesh

    mesh = load_mesh(path, normalize=True)
    if mesh.texture is not None and mesh.has_uvs:
        mesh.vertex_colors = None
    else:
        mesh.texture = None
        if mesh.vertex_colors is None:
            log.info("%s has neither a texture nor vertex colors: using a neutral material", path)
    return mesh


def generate(
    config: PipelineConfig,
    out: str | Path,
    *,
    force: bool = False,
    progress: bool = True,
    wait_seconds: float = 0.0,
) -> RunResult:
    """Run ``config`` into the new run directory ``out`` (refused if it holds files, unless ``force``).

    ``wait_seconds``: how long to wait for another process that holds ``out``
    (:meth:`~textmesh4d.rundir.RunDirectory.claim`) before RunInUseError."""
    validate(config)
    if not force:
        check_writable_run(out)
    check_priors(config)
    if config.from_mesh:
        load_user_mesh(
            config.from_mesh
        )  # a bad mesh file fails here, before the run directory exists
    run = RunDirectory(out, force=force)
    with run.claim(wait_seconds):
        run.save_config(config)
        return _Run(config, run, progress=progress).execute(None)


def check_writable_run(out: str | Path) -> None:
    """OutputExistsError if ``out`` exists and holds files (what RunDirectory refuses), without creating it."""
    from textmesh4d.errors import OutputExistsError

    path = Path(out)
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise OutputExistsError(f"{path} exists and is not empty; pass --force to reuse it")


def resume(run_dir: str | Path, *, progress: bool = True, wait_seconds: float = 0.0) -> RunResult:
    """Continue the run in ``run_dir`` from its last checkpoint, with the config it was started with.

    ``wait_seconds``: as for :func:`generate`; the checkpoint is read once the run is held."""
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    if not config_path.is_file():
        raise ConfigError(f"{run_dir} is not a run directory (no config.json)")
    run = RunDirectory(run_dir, force=True)
    with run.claim(wait_seconds):
        config = load_config(PipelineConfig, config_path)
        ckpt_path = run.path / CHECKPOINT_NAME
        checkpoint = read_checkpoint(ckpt_path) if ckpt_path.is_file() else None
        return _Run(config, run, progress=progress).execute(checkpoint)
