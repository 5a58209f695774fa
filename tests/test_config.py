"""Typed configs: overrides with the field's type, ranges, unknown keys, file round trip."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import pytest

from textmesh4d.config import apply_overrides, describe, field_docs, load_config, param, save_config
from textmesh4d.errors import ConfigError


@dataclass
class OptimConfig:
    lr: float = param(0.01, gt=0)
    """Learning rate."""
    steps: int = param(100, ge=1)
    """Number of steps."""
    betas: tuple[float, float] = (0.9, 0.99)
    """Adam betas."""


@dataclass
class StageConfig:
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Optimizer settings."""
    deformation: Literal["jacobian", "vertex"] = "jacobian"
    """Deformation parameterization."""
    use_arap: bool = True
    """Whether to add the ARAP term."""
    note: str | None = None
    """Free text."""


def test_overrides_take_the_field_type():
    cfg = apply_overrides(
        StageConfig(),
        [
            "optim.lr=0.5",
            "optim.steps=7",
            "deformation=vertex",
            "use_arap=false",
            "optim.betas=0.5,0.6",
        ],
    )
    assert cfg.optim.lr == 0.5 and isinstance(cfg.optim.lr, float)
    assert cfg.optim.steps == 7 and isinstance(cfg.optim.steps, int)
    assert cfg.deformation == "vertex"
    assert cfg.use_arap is False
    assert cfg.optim.betas == (0.5, 0.6)
    assert StageConfig().optim.lr == 0.01  # the original is untouched


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("optim.lr=0", "optim.lr=0.0 is out of range (must be > 0)"),
        ("optim.steps=0", "optim.steps=0 is out of range (must be >= 1)"),
        ("optim.steps=2.5", "is not an integer"),
        ("deformation=mesh", "is not one of jacobian, vertex"),
        ("optim.momentum=1", "unknown config key optim.momentum"),
        ("bogus=1", "unknown config key bogus"),
        ("use_arap=maybe", "is not true or false"),
        ("optim=3", "is a section"),
        ("lr", "is not of the form key=value"),
    ],
)
def test_bad_overrides_are_one_line_errors(override, message):
    with pytest.raises(ConfigError) as info:
        apply_overrides(StageConfig(), [override])
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_optional_and_save_load_round_trip(tmp_path):
    cfg = apply_overrides(StageConfig(), ["note=hello", "optim.steps=3"])
    assert apply_overrides(cfg, ["note=none"]).note is None
    path = save_config(cfg, tmp_path / "config.json")
    assert load_config(StageConfig, path) == cfg


def test_load_rejects_unknown_keys(tmp_path):
    path = tmp_path / "config.json"
    path.write_text('{"optim": {"lr": 0.1, "warmup": 3}}')
    with pytest.raises(ConfigError, match="unknown config key optim.warmup"):
        load_config(StageConfig, path)


def test_docs_and_describe():
    assert field_docs(OptimConfig)["lr"] == "Learning rate."
    rows = {key: (default, doc) for key, _, default, doc in describe(StageConfig)}
    assert rows["optim.steps"] == (100, "Number of steps.")
    assert rows["deformation"] == ("jacobian", "Deformation parameterization.")
