"""``textmesh4d doctor``: can this machine run a preset, and how long would it take?

One screen: torch and CUDA, the device and its free memory, which of the preset's models are
cached (offline) and the disk the missing ones need, the preset's peak memory per phase
(:data:`PEAK_MEMORY`: measured where the project has a measurement, an estimate otherwise)
against the device's free memory, the run time from the FLOP count
(:mod:`textmesh4d.flops_phases`) at the device's dense peak and at 40 % of it, and one
go/no-go line. :func:`diagnose` takes a :class:`DeviceInfo` so that any device can be posed.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from textmesh4d.errors import ConfigError

GO, NO_GO = 0, 3
"""Exit codes of ``doctor``: 0 go, 3 no-go (1 and 2 are usage and input errors)."""
GIB = 2**30
CPU_FLOPS_PER_CYCLE = 32
"""fp32 FLOPs a core retires per cycle at best (AVX2: two 8-lane FMA units)."""
CPU_CLOCK_HZ = 2.5e9
"""Assumed sustained all-core clock of a CPU (its peak is an estimate, labelled so)."""
MAX_HOURS = 48.0
"""Default longest run ``doctor`` calls a go (at 40 % of the device's peak)."""
MEMORY_MARGIN = 0.9
"""Fraction of the device's free memory a phase's peak may use (allocator slack)."""


@dataclass(frozen=True)
class DeviceInfo:
    """What ``doctor`` needs to know of the device a run would use."""

    name: str
    """Its name (the GPU's, or the CPU's model)."""
    kind: str
    """``cuda`` or ``cpu``."""
    total_bytes: int
    """Device memory (CPU: the machine's RAM)."""
    free_bytes: int
    """Free device memory now (CPU: available RAM)."""
    tflops: float
    """Dense fp16/bf16 tensor peak (CUDA) or fp32 vector peak (CPU), TFLOP/s."""
    peak_source: str
    """Where ``tflops`` comes from (a spec sheet, or "estimate")."""


@dataclass(frozen=True)
class PeakMemory:
    """Peak memory of one phase of a preset on one kind of device."""

    preset: str
    """Preset name."""
    device: str
    """``cuda`` or ``cpu``."""
    phase: str
    """neus, refine or dynamic."""
    gib: float
    """Peak GiB."""
    measured: bool
    """True for a measurement, False for an estimate."""
    source: str
    """The measurement (docs/performance.md section and commit) or how it is estimated."""


_PERF = "docs/performance.md, Paper scale"
_REH = f"{_PERF}: generate --preset paper-rehearsal, phase peak RSS at d3868ac"
_EST = f"{_PERF}: CUDA estimate (fp16 priors; chunked NeuS render ≈ refine + 2 GiB)"
PEAK_MEMORY: tuple[PeakMemory, ...] = (
    # CPU, fp32: the rehearsal measured the architectures `paper` loads
    *(
        PeakMemory(p, "cpu", phase, gib, True, _REH)
        for p in ("paper", "paper-rehearsal", "paper-lowvram")
        for phase, gib in (("neus", 12.4), ("refine", 12.9), ("dynamic", 15.5))
    ),
    *(
        PeakMemory(p, "cuda", phase, gib, False, _EST)
        for p in ("paper", "paper-rehearsal")
        for phase, gib in (("neus", 9.0), ("refine", 7.0), ("dynamic", 7.0))
    ),
    *(
        PeakMemory("paper-lowvram", "cuda", phase, gib, False, _EST)
        for phase, gib in (("neus", 9.0), ("refine", 7.0), ("dynamic", 6.0))
    ),
    *(
        PeakMemory("cpu-tiny", device, phase, 1.0, False, "estimate: tiny priors, imports ≈ 1 GiB")
        for device in ("cpu", "cuda")
        for phase in ("neus", "refine", "dynamic")
    ),
)
"""Peak memory per preset, device kind and phase; one row each."""


def peak_memory(preset: str, device: str) -> list[PeakMemory]:
    """The rows of :data:`PEAK_MEMORY` for ``preset`` on ``device``; none when unknown."""
    return [row for row in PEAK_MEMORY if row.preset == preset and row.device == device]


# ----------------------------------------------------------------------- the device
def cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo), else what the platform module says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def detect_device(name: str = "auto") -> DeviceInfo:
    """The device a run with ``device=name`` would use, its memory and its peak."""
    import torch

    from textmesh4d.flops import gpu_peak
    from textmesh4d.memory import meminfo_bytes

    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {name}: torch {torch.__version__} sees no CUDA device")
    want_cuda = name.startswith("cuda") or (name == "auto" and torch.cuda.is_available())
    if want_cuda and torch.cuda.is_available():
        index = torch.device(name if name != "auto" else "cuda").index or 0
        free, total = torch.cuda.mem_get_info(index)
        label = torch.cuda.get_device_name(index)
        match = gpu_peak(label)
        if match is None:
            return DeviceInfo(label, "cuda", total, free, 0.0, "unknown card: no peak on file")
        return DeviceInfo(label, "cuda", total, free, match.tflops, match.source)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    total = meminfo_bytes("MemTotal") or 0
    free = meminfo_bytes("MemAvailable") or total
    tflops = (cores or 1) * CPU_CLOCK_HZ * CPU_FLOPS_PER_CYCLE / 1e12
    source = f"estimate: {cores} cores × {CPU_CLOCK_HZ / 1e9:.1f} GHz × {CPU_FLOPS_PER_CYCLE} FLOP"
    return DeviceInfo(cpu_name(), "cpu", total, free, tflops, source)


# ----------------------------------------------------------------------- the report
@dataclass
class Diagnosis:
    """The findings of :func:`diagnose`: the report's lines and the verdict."""

    lines: list[str] = field(default_factory=list)
    """The report, one screen."""
    reasons: list[str] = field(default_factory=list)
    """Why not (empty for a go)."""

    @property
    def go(self) -> bool:
        return not self.reasons

    @property
    def exit_code(self) -> int:
        return GO if self.go else NO_GO


def _time(seconds: float) -> str:
    if seconds >= 86400 * 2:
        return f"{seconds / 86400:.1f} days"
    if seconds >= 3600:
        return f"{seconds / 3600:.1f} h"
    if seconds >= 60:
        return f"{seconds / 60:.1f} min"
    return f"{seconds:.1f} s"


def run_estimate(cfg, device: DeviceInfo) -> tuple[float, float, float]:
    """(FLOPs of the run, seconds at ``device``'s peak, seconds at 40 % of it)."""
    from textmesh4d.flops import PLAUSIBLE_UTILIZATION
    from textmesh4d.flops_phases import dynamic_phase_count, phase_counts, run_flops

    # a run from a mesh skips the static stage: its phases are not even counted
    flops = run_flops([dynamic_phase_count(cfg)] if cfg.from_mesh else phase_counts(cfg))
    if device.tflops <= 0:
        return flops, float("inf"), float("inf")
    peak = flops / (device.tflops * 1e12)
    return flops, peak, peak / PLAUSIBLE_UTILIZATION


def estimate_line(cfg, device: DeviceInfo) -> str:
    """One line: the run's FLOPs and its time at the device's peak and at 40 %."""
    flops, peak, plausible = run_estimate(cfg, device)
    return (
        f"estimate: {flops / 1e15:.3g} PFLOP counted; on {device.name} "
        f"({device.tflops:.3g} TFLOP/s) at least {_time(peak)}, about {_time(plausible)} at 40 %"
    )


def diagnose(preset: str, device: DeviceInfo, *, max_hours: float = MAX_HOURS) -> Diagnosis:
    """The report for ``preset`` on ``device``, and its verdict."""
    import torch

    from textmesh4d.guidance.models import KNOWN_MODELS, check_model, hub_cache_dir
    from textmesh4d.guidance.presets import preset_models
    from textmesh4d.pipeline import resolve_config

    cfg = resolve_config(preset, prompt="a panda dancing")
    out = Diagnosis()
    say, why = out.lines.append, out.reasons.append
    cuda = torch.version.cuda or "none (CPU build)"
    say(f"textmesh4d doctor: preset {preset}")
    say(f"torch {torch.__version__}, CUDA {cuda}")
    say(
        f"device: {device.name} ({device.kind}), {device.free_bytes / GIB:.1f} GiB free "
        f"of {device.total_bytes / GIB:.1f} GiB"
    )
    models = preset_models(cfg.priors)
    sizes = {s.id: s.size_gb for s in KNOWN_MODELS}
    missing_gb = 0.0
    if not models:
        say("models: none to download (random-weight priors)")
    for source, filename in models:
        ok = check_model(source, filename).available
        name = f"{source}/{filename}" if filename else source
        say(f"  {'cached ' if ok else 'missing'} {name} (~{sizes.get(source, 0.0):.1f} GB)")
        if not ok:
            missing_gb += sizes.get(source, 0.0)
    if missing_gb:
        cache = hub_cache_dir()
        probe = next((p for p in (cache, *cache.parents) if p.exists()), Path("/"))
        free_gb = shutil.disk_usage(probe).free / 1e9
        say(f"  missing models need ~{missing_gb:.1f} GB; {free_gb:.1f} GB free at {probe}")
        why(f"models missing (textmesh4d models download --preset {preset})")
        if free_gb < missing_gb:
            why(f"not enough disk for the models ({free_gb:.1f} < {missing_gb:.1f} GB)")
    rows = peak_memory(preset, device.kind)
    budget = device.free_bytes * MEMORY_MARGIN / GIB
    if not rows:
        say(f"peak memory: no figure for {preset} on {device.kind}")
        why("no peak-memory figure for this preset and device")
    for row in rows:
        fits = row.gib <= budget
        label = "measured" if row.measured else "estimate"
        say(
            f"  {row.phase:8s} {row.gib:5.1f} GiB ({label}) "
            f"{'fits' if fits else 'DOES NOT FIT'} {budget:.1f} GiB usable"
        )
        if not fits:
            why(f"{row.phase} needs {row.gib:.1f} GiB, {budget:.1f} GiB usable")
    if rows:
        say(f"  memory figures: {rows[0].source}")
    flops, peak, plausible = run_estimate(cfg, device)
    say(
        f"run: {flops / 1e15:.3g} PFLOP counted; at the peak ({device.tflops:.3g} TFLOP/s, "
        f"{device.peak_source}) {_time(peak)}, at 40 % {_time(plausible)}"
    )
    if plausible > max_hours * 3600:
        why(f"about {_time(plausible)} at 40 % of the peak (over {max_hours:g} h)")
    verdict = "GO" if out.go else "NO-GO: " + "; ".join(out.reasons)
    say(f"{verdict}")
    return out
