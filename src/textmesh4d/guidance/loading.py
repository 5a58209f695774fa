"""How a prior's models are loaded: one config shared by every prior config.

:class:`ModelLoadingConfig` holds where the weights come from (published, tiny random,
full-size random), their dtype and the attention kernel; each prior config (SDSConfig,
MVDreamConfig, VSDConfig, VideoSDSConfig) has it as its field ``loading``.

The keys these fields had before they moved — ``priors.sds.weights``,
``priors.video.precision``, ``priors.mvdream.attention`` — still work: in ``--set``
overrides and saved config.json files (through ``__config_aliases__``, read by
textmesh4d.config), as constructor keywords (``SDSConfig(weights=...)``) and as
attributes (``config.precision``), all of them reading and writing ``loading``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

from textmesh4d.guidance.score_distillation import AttentionBackend, Precision, WeightSource

T = TypeVar("T")

FLAT_KEYS = ("weights", "precision", "attention", "compile")
"""The loading fields a prior config also takes directly (the first three it used to hold;
``priors.sds.compile`` as ``priors.sds.loading.compile``)."""


@dataclass
class ModelLoadingConfig:
    """Where a prior's weights come from, their dtype and the attention kernel."""

    weights: WeightSource = WeightSource.PRETRAINED
    """``pretrained``: the published weights (downloaded once, read from the cache);
    ``tiny-random``: tiny models of the same architecture (tests, cpu-tiny); ``random``:
    the published architecture at full size, built from the shipped config files with
    seeded random weights (paper-rehearsal): nothing is downloaded, outputs are meaningless."""
    precision: Precision = Precision.AUTO
    """Weight dtype: fp16 on CUDA and fp32 on CPU by default (text encoders stay fp32)."""
    attention: AttentionBackend = AttentionBackend.SDPA
    """Attention kernel of the UNets (SDPA: flash / memory-efficient kernels on CUDA)."""
    compile: bool = False
    """``torch.compile`` the UNet when the prior is built on CUDA (fused kernels: equal to
    float tolerance, not bitwise; the first calls pay the compilation); ignored elsewhere."""


def _flat_property(name: str) -> property:
    def get(self):
        return getattr(self.loading, name)

    def set_(self, value) -> None:
        setattr(self.loading, name, value)

    return property(get, set_, doc=f"Alias of ``loading.{name}``.")


def flat_loading_keys(cls: type[T]) -> type[T]:
    """Let a prior config dataclass with a ``loading`` field take and give the old flat keys.

    Adds ``weights`` / ``precision`` / ``attention`` as constructor keywords and as
    properties reading and writing ``loading``, and declares them as config aliases so
    that ``--set`` overrides and saved configs with the old keys still resolve.
    """
    init = cls.__init__

    def __init__(self, *args, **kwargs) -> None:
        flat = {k: kwargs.pop(k) for k in FLAT_KEYS if k in kwargs}
        init(self, *args, **kwargs)
        for key, value in flat.items():
            setattr(self.loading, key, value)

    __init__.__doc__ = init.__doc__
    cls.__init__ = __init__
    for key in FLAT_KEYS:
        setattr(cls, key, _flat_property(key))
    cls.__config_aliases__ = {k: f"loading.{k}" for k in FLAT_KEYS}
    return cls
