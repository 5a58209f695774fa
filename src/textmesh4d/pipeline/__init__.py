"""The whole text-to-4D pipeline in one run directory, with checkpoints and resume.

``generate``: static stage (text → canonical textured mesh) → dynamic stage (video score
distillation → L frames) → exports, metrics. ``animate`` (``from_mesh``): a user's mesh
goes straight to the dynamic stage — its texture if it has one, else its vertex colors,
else the renderer's neutral gray.

Run directory::

    RUN/
      config.json            the resolved PipelineConfig (what --resume reads back)
      run.log                the log
      metrics.json           loss curves, geometry metrics, CLIP score, wall time, peak memory
      checkpoints/latest.pt  the last checkpoint (atomic; torch.save, read with weights_only)
      previews/*.png         renders while running
      canonical.glb          the static stage's textured mesh (generate only)
      result.safetensors     canonical vertices, faces, frames, UVs, texture (exact floats)
      animation.glb/.usd/_obj/.mp4/.gif/_sheet.png   the exports

A checkpoint is written every ``checkpoints.every`` steps of every optimization loop and at
every phase change; it holds the stage's parameters, optimizer states, every random
generator (the stages', the guidances', torch's, numpy's, Python's), the step and the
curves so far. :func:`resume` continues from it exactly: on the CPU with a fixed seed the
resumed run's results are bit-identical to an uninterrupted run's, and a killed run loses
at most ``every`` steps.

The package splits by concern: :mod:`~textmesh4d.pipeline.config` (configs, presets,
:func:`resolve_config`), :mod:`~textmesh4d.pipeline.run` (the stages in order, previews,
exports, metrics; :func:`generate`, :func:`resume`) and :mod:`~textmesh4d.pipeline.state`
(the checkpoint file and the random generators).
"""

from __future__ import annotations

from textmesh4d.pipeline.config import (
    PIPELINE_PRESETS,
    CheckpointConfig,
    EvaluationConfig,
    ExportConfig,
    PipelineConfig,
    cpu_tiny_config,
    paper_config,
    paper_lowvram_config,
    paper_rehearsal_config,
    resolve_config,
)
from textmesh4d.pipeline.run import (
    RESULT_NAME,
    RunResult,
    check_priors,
    check_writable_run,
    generate,
    load_user_mesh,
    resume,
)
from textmesh4d.pipeline.state import CHECKPOINT_NAME, STAGES

__all__ = [
    "CHECKPOINT_NAME",
    "PIPELINE_PRESETS",
    "RESULT_NAME",
    "STAGES",
    "CheckpointConfig",
    "EvaluationConfig",
    "ExportConfig",
    "PipelineConfig",
    "RunResult",
    "check_priors",
    "check_writable_run",
    "cpu_tiny_config",
    "generate",
    "load_user_mesh",
    "paper_config",
    "paper_lowvram_config",
    "paper_rehearsal_config",
    "resolve_config",
    "resume",
]
