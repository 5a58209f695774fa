"""GPUs of a batch: how many each job reserves, and when a job may share a GPU.

Ray gives each task the GPUs it reserved (``num_gpus``) through ``CUDA_VISIBLE_DEVICES``; a
fraction below 1 lets that many jobs share one device (0.5: two per GPU). Ray does not look at
memory, so a fraction is allowed only for a preset whose measured peak GPU memory is in
:func:`measured_peak`; the task checks it against its card (:func:`check_share`) before it
runs, and fails with one line when the card is too small.
"""

from __future__ import annotations

from dataclasses import dataclass

from textmesh4d.errors import TextMesh4DError

CUDA_CONTEXT_GIB = 0.6
"""GPU memory of one process's CUDA context and kernels, outside torch's allocations (each job
sharing a device is its own process)."""


@dataclass(frozen=True)
class MeasuredPeak:
    """The peak GPU memory one job of a preset needs, and where that number comes from."""

    gib: float
    """Peak allocated GPU memory of one job, GiB (torch.cuda.max_memory_allocated)."""
    source: str
    """Where and how it was measured."""


def measured_peak(preset: str) -> MeasuredPeak | None:
    """The peak GPU memory one job of ``preset`` needs, where it is known: none for a preset
    that runs on the CPU, else the largest *measured* CUDA phase peak of
    :data:`textmesh4d.doctor.PEAK_MEMORY` (the project's one table of peaks); None when no GPU
    figure is measured (``paper``, ``paper-lowvram`` and ``paper-rehearsal`` today: their
    CUDA rows are estimates, and the CPU rehearsal's resident peak is not a GPU figure)."""
    from textmesh4d.doctor import peak_memory
    from textmesh4d.pipeline.config import PIPELINE_PRESETS

    if preset in PIPELINE_PRESETS and PIPELINE_PRESETS[preset]().device == "cpu":
        return MeasuredPeak(0.0, f"preset {preset} runs on the CPU (device=cpu): no GPU memory")
    rows = [row for row in peak_memory(preset, "cuda") if row.measured]
    if not rows:
        return None
    top = max(rows, key=lambda row: row.gib)
    return MeasuredPeak(top.gib, top.source)


def measured_presets() -> list[str]:
    """The presets that may share a GPU (``--gpus-per-job`` below 1): those with a
    :func:`measured_peak`."""
    from textmesh4d.pipeline.config import PIPELINE_PRESETS

    return [name for name in PIPELINE_PRESETS if measured_peak(name) is not None]


class GpuShareError(TextMesh4DError):
    """A fraction of a GPU per job that the preset's measured peak does not allow."""


def check_gpus(gpus: float, preset: str) -> None:
    """GpuShareError in one line for a GPU count Ray cannot reserve, or a share not measured."""
    if gpus > 1 and gpus != int(gpus):
        raise GpuShareError(f"--gpus-per-job {gpus:g}: give a whole number above 1")
    if 0 < gpus < 1 and measured_peak(preset) is None:
        known = ", ".join(measured_presets())
        raise GpuShareError(
            f"--gpus-per-job {gpus:g} shares a GPU, but preset {preset} has no measured peak GPU "
            f"memory to check that {round(1 / gpus)} jobs fit one (measured: {known}); use "
            "--gpus-per-job 1"
        )


def check_share(gpus: float, preset: str, total_bytes: int) -> None:
    """GpuShareError when ``gpus`` of a card of ``total_bytes`` cannot hold one job's peak."""
    peak = measured_peak(preset) if 0 < gpus < 1 else None
    if peak is None or peak.gib == 0.0:
        return
    need = peak.gib + CUDA_CONTEXT_GIB
    have = gpus * total_bytes / 2**30
    if need > have:
        raise GpuShareError(
            f"--gpus-per-job {gpus:g}: a {preset} job needs {need:.1f} GiB of GPU memory, "
            f"{gpus:g} of this GPU is {have:.1f} GiB; use a larger share"
        )
