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


@pytest.fixture
def offline_one_thread(monkeypatch):
    """Reference-parity tests: no hub access (local folders only) and one CPU thread, which
    bit-exact agreement with stored reference outputs needs."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
