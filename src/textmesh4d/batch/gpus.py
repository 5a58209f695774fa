"""GPUs of a batch: how many each job reserves, and when a job may share a GPU.

Ray gives each task the GPUs it reserved (``num_gpus``) through ``CUDA_VISIBLE_DEVICES``; a
fraction below 1 lets that many jobs share one device (0.5: two per GPU). Ray does not look at
memory, so a fraction is allowed only for a preset whose measured peak GPU memory is in
:data:`MEASURED_PEAKS`; the task checks it against its card (:func:`check_share`) before it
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


MEASURED_PEAKS: dict[str, MeasuredPeak] = {
    "cpu-tiny": MeasuredPeak(0.0, "the preset runs on the CPU (device=cpu): no GPU memory"),
}
"""Presets that may share a GPU (``--gpus-per-job`` below 1). ``paper``, ``paper-lowvram`` and
``paper-rehearsal`` are not listed: their peak on a GPU has not been measured (the CPU
rehearsal's 15.8 GiB resident peak in fp32, docs/performance.md, is not a GPU figure)."""


class GpuShareError(TextMesh4DError):
    """A fraction of a GPU per job that the preset's measured peak does not allow."""


def check_gpus(gpus: float, preset: str) -> None:
    """GpuShareError in one line for a GPU count Ray cannot reserve, or a share not measured."""
    if gpus > 1 and gpus != int(gpus):
        raise GpuShareError(f"--gpus-per-job {gpus:g}: give a whole number above 1")
    if 0 < gpus < 1 and preset not in MEASURED_PEAKS:
        known = ", ".join(MEASURED_PEAKS)
        raise GpuShareError(
            f"--gpus-per-job {gpus:g} shares a GPU, but preset {preset} has no measured peak GPU "
            f"memory to check that {round(1 / gpus)} jobs fit one (measured: {known}); use "
            "--gpus-per-job 1"
        )


def check_share(gpus: float, preset: str, total_bytes: int) -> None:
    """GpuShareError when ``gpus`` of a card of ``total_bytes`` cannot hold one job's peak."""
    if not 0 < gpus < 1 or preset not in MEASURED_PEAKS:
        return
    peak = MEASURED_PEAKS[preset]
    if peak.gib == 0.0:
        return
    need = peak.gib + CUDA_CONTEXT_GIB
    have = gpus * total_bytes / 2**30
    if need > have:
        raise GpuShareError(
            f"--gpus-per-job {gpus:g}: a {preset} job needs {need:.1f} GiB of GPU memory, "
            f"{gpus:g} of this GPU is {have:.1f} GiB; use a larger share"
        )
