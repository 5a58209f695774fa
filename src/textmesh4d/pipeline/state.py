"""A run's checkpoint state: the checkpoint file, the random generators and the guidances' own state.

A checkpoint (``checkpoints/latest.pt`` in the run directory, written atomically with
``torch.save`` and read back with ``weights_only``) holds the stage it was taken in, the
stages' parameters and optimizer states, every random generator (torch's, CUDA's, numpy's
legacy global one, Python's, and each guidance's), the step and the curves so far. What
goes in is plain tensors, numbers, strings, lists and dicts, so that the safe loader reads it.
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from textmesh4d.errors import TextMesh4DError
from textmesh4d.guidance.base import Guidance

CHECKPOINT_NAME = "checkpoints/latest.pt"
"""Path of the checkpoint inside a run directory."""
STAGES = ("static", "dynamic", "export", "done")
"""The pipeline's stages in order (a checkpoint records the one it was taken in)."""


def guidance_state(guidance: Guidance | None) -> dict:
    """A guidance's own state: its random generator and trainable parameters (e.g. VSD's LoRA)."""
    if guidance is None:
        return {}
    gen = getattr(guidance, "generator", None)
    return {
        "generator": gen.get_state() if isinstance(gen, torch.Generator) else None,
        "params": [p.detach().clone() for p in guidance.parameters()],
    }


def load_guidance_state(guidance: Guidance | None, state: dict) -> None:
    if guidance is None or not state:
        return
    gen = getattr(guidance, "generator", None)
    if isinstance(gen, torch.Generator) and state["generator"] is not None:
        gen.set_state(state["generator"])
    with torch.no_grad():
        for p, saved in zip(guidance.parameters(), state["params"]):
            p.copy_(saved)


def rng_state() -> dict:
    # libraries may draw from numpy's legacy global generator: it is part of the state
    np_state = np.random.get_state()  # noqa: NPY002
    state = {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), *np_state[2:]],
        "python": random.getstate(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), *rest))  # noqa: NPY002
    random.setstate(tuples(state["python"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def tuples(x):
    """Lists back to tuples (random.setstate needs the exact nesting)."""
    return tuple(tuples(v) for v in x) if isinstance(x, (list, tuple)) else x


def read_checkpoint(path: Path) -> dict:
    """The checkpoint at ``path``; TextMesh4DError naming it if it is torn or foreign."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a torn or foreign file: say which, do not guess
        raise TextMesh4DError(f"cannot read checkpoint {path}: {exc}") from None
