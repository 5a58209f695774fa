"""Peak memory of each phase of a run: resident memory (CPU) and allocated memory (CUDA).

The process's peak resident set size (``VmHWM``) is reset at the start of each phase by
writing ``5`` to ``/proc/self/clear_refs`` (Linux ≥ 4.0) and read at its end, so each
phase reports its own peak. Where the reset is refused or there is no ``/proc``, the
peaks are the process's since its start (``getrusage``) and each record says so
(``"since": "process start"``). On CUDA, torch's allocator peak is reset and read the same way.

    memory = PhaseMemory(device)
    memory.start("static/neus")
    ...
    memory.start("static/refine")   # ends static/neus
    memory.stop()
    memory.phases  # {"static/neus": {"peak_rss_mib": ..., ...}, ...}
"""

from __future__ import annotations

import logging
import resource
from pathlib import Path

import torch

log = logging.getLogger(__name__)

_STATUS = Path("/proc/self/status")
_MEMINFO = Path("/proc/meminfo")
_CLEAR_REFS = Path("/proc/self/clear_refs")
MIB = 2**20


def _proc_kib(path: Path, field: str) -> int | None:
    """A ``kB`` field of a /proc file such as /proc/self/status, or None where unavailable."""
    try:
        for line in path.read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _status_kib(field: str) -> int | None:
    """A ``kB`` field of /proc/self/status (VmHWM, VmRSS), or None where unavailable."""
    return _proc_kib(_STATUS, field)


def meminfo_bytes(field: str) -> int | None:
    """A field of /proc/meminfo (MemTotal, MemAvailable) in bytes, or None where unavailable."""
    kib = _proc_kib(_MEMINFO, field)
    return None if kib is None else kib * 1024


def reset_peak_rss() -> bool:
    """Reset the process's peak resident set size; False where the system refuses."""
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return True


def peak_rss_mib() -> float:
    """Peak resident memory since the last reset (else since the start), in MiB."""
    kib = _status_kib("VmHWM")
    if kib is None:
        kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kib / 1024.0


def current_rss_mib() -> float | None:
    """Resident memory now, in MiB (None where /proc is unavailable)."""
    kib = _status_kib("VmRSS")
    return None if kib is None else kib / 1024.0


class PhaseMemory:
    """Records the peak memory of consecutive named phases of one process."""

    def __init__(self, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        self.phases: dict[str, dict[str, float | str | None]] = {}
        """Phase name → peak_rss_mib, rss_at_end_mib, (cuda_peak_allocated_mib), since."""
        self._name: str | None = None
        self._reset_ok = False

    def process_peak_bytes(self) -> int:
        """Peak resident memory of the process so far: the largest phase peak or the running
        one (resetting the peak also resets getrusage's ``ru_maxrss``)."""
        peaks = [r["peak_rss_mib"] for r in self.phases.values()] + [peak_rss_mib()]
        return int(max(p for p in peaks if isinstance(p, float)) * MIB)

    def start(self, name: str) -> None:
        """End the running phase (if any) and start ``name``."""
        self.stop()
        self._reset_ok = reset_peak_rss()
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
        self._name = name

    def stop(self) -> None:
        """End the running phase and record its peaks (logged at INFO)."""
        if self._name is None:
            return
        record: dict[str, float | str | None] = {
            "peak_rss_mib": round(peak_rss_mib(), 1),
            "rss_at_end_mib": None if (rss := current_rss_mib()) is None else round(rss, 1),
            "since": "phase start" if self._reset_ok else "process start",
        }
        if self.device.type == "cuda":
            peak = torch.cuda.max_memory_allocated(self.device) / MIB
            record["cuda_peak_allocated_mib"] = round(peak, 1)
        name, self._name = self._name, None
        if name in self.phases:  # a phase resumed or repeated: keep the larger peak
            old = self.phases[name]
            for key in ("peak_rss_mib", "cuda_peak_allocated_mib"):
                if isinstance(old.get(key), float) and isinstance(record.get(key), float):
                    record[key] = max(old[key], record[key])  # type: ignore[type-var]
        self.phases[name] = record
        log.info(
            "memory %s: peak resident %.0f MiB, %s MiB at its end",
            name,
            record["peak_rss_mib"],
            record["rss_at_end_mib"],
        )
