"""The dynamic stage of a run with several clips (:attr:`PipelineConfig.clips`).

The static stage (or the user's mesh) gives one canonical mesh; :class:`ClipRunner` then
runs one dynamic stage per clip on it, in order, with the video prior's weights loaded once
(one guidance per clip prompt, sharing them: :func:`~textmesh4d.guidance.registry.build_guidances`).
A finished clip's frames and loss curves go to its own checkpoint,
``checkpoints/clip_<name>.pt``, and the run's checkpoint records which clip is next, so
``--resume`` continues in the clip a run stopped in (from that clip's last step checkpoint)
and reads the finished ones back.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from textmesh4d.errors import TextMesh4DError
from textmesh4d.fileio import write_with
from textmesh4d.pipeline.clips import clip_dynamic_config
from textmesh4d.pipeline.state import read_checkpoint

if TYPE_CHECKING:
    from textmesh4d.export.clips import MeshClips
    from textmesh4d.geometry.mesh import Mesh
    from textmesh4d.pipeline.run import _Run


def clip_checkpoint_name(name: str) -> str:
    """Path of a finished clip's checkpoint inside a run directory."""
    return f"checkpoints/clip_{name}.pt"


class ClipRunner:
    """The clips of one :class:`~textmesh4d.pipeline.run._Run`: which is next, the finished
    ones' frames, one video guidance per clip."""

    def __init__(self, run: _Run) -> None:
        self.run = run
        self.clips = list(run.config.clips)
        self.index = 0
        """The clip running (or next to run); ``len(clips)`` once all are done."""
        self.frames: dict[str, torch.Tensor] = {}
        """Finished clips' (L,V,3) frames."""
        self.histories: dict[str, list[dict[str, float]]] = {}
        """Finished clips' per-step loss records."""
        self.guidances: list | None = None

    def dynamic_config(self, index: int):
        cfg = self.run.config
        return clip_dynamic_config(cfg.dynamic, self.clips[index], cfg.export.fps)

    # ----------------------------------------------------------------- checkpoints
    def state(self) -> dict:
        return {"index": self.index, "done": list(self.frames)}

    def load_state(self, state: dict | None) -> None:
        if not state:
            return
        self.index = int(state["index"])
        for name in state["done"]:
            path = self.run.run.path / clip_checkpoint_name(name)
            if not path.is_file():
                raise TextMesh4DError(
                    f"{path}: the checkpoint of finished clip {name!r} is missing"
                )
            saved = read_checkpoint(path)
            self.frames[name] = saved["frames"]
            self.histories[name] = list(saved["history"])

    # ----------------------------------------------------------------- the stage
    def build_video(self):
        """Every clip's video guidance (weights loaded once); returns the current clip's."""
        from textmesh4d.guidance.registry import build_guidances

        run = self.run
        prompts = [clip.prompt for clip in self.clips]
        self.guidances = build_guidances(run.config.priors.video, prompts, device=run.device)
        return self.guidances[min(self.index, len(self.clips) - 1)]

    def run_dynamic(self) -> None:
        run = self.run
        if self.index < len(self.clips):
            run.memory.start("dynamic/build")
            run.build_video()  # loads the interrupted clip's saved guidance state
        while self.index < len(self.clips):
            clip = self.clips[self.index]
            run.guidance_video = self.guidances[self.index]
            if run.saved_dynamic is None:
                # a clip starting afresh: the random state where the run left it, before the
                # stage is built (as in a run that never stopped)
                run._resume_rng()
            frames = run.dynamic_clip(self.dynamic_config(self.index), clip.name)
            saved = {"frames": frames.cpu(), "history": list(run.dynamic_history)}
            path = run.run.path_for(clip_checkpoint_name(clip.name))
            write_with(path, lambda tmp, s=saved: torch.save(s, tmp))
            self.frames[clip.name] = saved["frames"]
            self.histories[clip.name] = saved["history"]
            run.dynamic, run.dynamic_step, run.dynamic_history = None, 0, []
            self.index += 1
            if self.index < len(self.clips):  # the checkpoint holds the next clip's guidance
                run.guidance_video = self.guidances[self.index]
            run.checkpoint()  # the seam: a run stopped here resumes at the next clip
        run.frames = self.frames[self.clips[0].name]
        run.enter("export")
        run.checkpoint()

    # ----------------------------------------------------------------- results
    def animation(self, canonical: Mesh, fps: float) -> MeshClips:
        """Every clip as one :class:`~textmesh4d.export.clips.MeshClips` of ``canonical``."""
        from textmesh4d.export import MeshSequence
        from textmesh4d.export.clips import MeshClips

        mesh = canonical.to("cpu")
        return MeshClips(
            {
                clip.name: MeshSequence(
                    mesh, self.frames[clip.name].cpu(), fps, loop=self.dynamic_config(i).loop
                )
                for i, clip in enumerate(self.clips)
            }
        )

    def tensors(self) -> dict[str, torch.Tensor]:
        """result.safetensors' entries of the clips: ``frames_<name>`` each."""
        # copies: the first clip's frames are also the run's ``frames`` (safetensors shares none)
        return {f"frames_{name}": frames.clone() for name, frames in self.frames.items()}

    def metrics(self, canonical: Mesh) -> dict[str, Any]:
        """metrics.json's ``clips``: each clip's prompt, frames, loop and geometry figures."""
        from textmesh4d.geometry.metrics import motion_figures

        rest = canonical.vertices.detach().cpu()
        faces = canonical.faces.cpu()
        out = {}
        for i, clip in enumerate(self.clips):
            frames = self.frames[clip.name].cpu()
            out[clip.name] = {
                "prompt": clip.prompt,
                "frames": int(frames.shape[0]),
                "loop": self.dynamic_config(i).loop,
                **motion_figures(frames, rest, faces),
            }
        return out
