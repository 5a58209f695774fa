"""Shared test set-up: CPU only, one thread per worker, deterministic seeds."""

from __future__ import annotations

import os

import pytest
import torch

# Two xdist workers on two cores: one thread each keeps timings stable.
torch.set_num_threads(1)
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


def pytest_report_header(config):
    """The instruction set torch dispatches to, and any caps set (.ci/run's second run):
    the reference-fixture bounds are measured per instruction set (benchmarks/isa_spread.py)."""
    caps = ("ATEN_CPU_CAPABILITY", "MKL_ENABLE_INSTRUCTIONS", "ONEDNN_MAX_CPU_ISA")
    set_caps = " ".join(f"{k}={os.environ[k]}" for k in caps if k in os.environ)
    return (
        f"torch CPU capability: {torch.backends.cpu.get_cpu_capability()} ({set_caps or 'no caps'})"
    )


@pytest.fixture
def offline_one_thread(monkeypatch):
    """Reference-parity tests: no hub access (local folders only) and one CPU thread, the
    set-up the stored references were computed in (their bounds hold at 1 and 2 threads)."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
