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
