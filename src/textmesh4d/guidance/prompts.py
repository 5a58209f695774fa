"""Prompt encoding: negative prompts, view-dependent suffixes, the 77-token limit.

A diffusion prior is conditioned on the CLIP text encoding of the prompt (padded to the
tokenizer's ``model_max_length``, 77 for CLIP) and, for classifier-free guidance, on the
encoding of a negative prompt (empty by default). With view-dependent prompting the
prompt gets a suffix naming the side the camera sees, as in DreamFusion:
``"<prompt>, front view"`` and likewise ``side``, ``back``, ``overhead``.

Views by camera angle (our orbit convention: azimuth 0 looks at the object's front, +Z):
elevation above ``overhead_threshold_deg`` → overhead; else |azimuth| ≤
``front_threshold_deg`` → front; |azimuth| ≥ 180 − ``back_threshold_deg`` → back; else side.
"""

from __future__ import annotations

import enum
import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from textmesh4d.config import param
from textmesh4d.errors import ConfigError


class View(enum.Enum):
    """The side of the object a camera sees, in the order of :attr:`PromptEmbeddings.views`."""

    FRONT = "front"
    SIDE = "side"
    BACK = "back"
    OVERHEAD = "overhead"


@dataclass
class PromptConfig:
    """How a prompt becomes conditioning."""

    negative_prompt: str = ""
    """Text the unconditional branch of classifier-free guidance is conditioned on."""
    view_dependent: bool = True
    """Append ", front view" / ", side view" / ", back view" / ", overhead view" by camera."""
    front_threshold_deg: float = param(45.0, ge=0.0, le=180.0)
    """|azimuth| up to this is the front view (degrees)."""
    back_threshold_deg: float = param(45.0, ge=0.0, le=180.0)
    """|azimuth| from 180 minus this is the back view (degrees)."""
    overhead_threshold_deg: float = param(60.0, ge=0.0, le=90.0)
    """Elevation above this is the overhead view (degrees)."""


def check_prompt(prompt: str) -> str:
    """The prompt stripped of surrounding space; ConfigError if nothing is left."""
    if not isinstance(prompt, str) or not prompt.strip():
        raise ConfigError("the prompt is empty; give a text describing the object")
    return prompt.strip()


def view_prompt(prompt: str, view: View) -> str:
    """``prompt`` with the suffix of ``view``."""
    return f"{prompt}, {view.value} view"


def view_indices(elevation_deg: Tensor, azimuth_deg: Tensor, config: PromptConfig) -> Tensor:
    """(B,) long index into :class:`View` of cameras at elevation/azimuth (B,) degrees."""
    a = torch.remainder(azimuth_deg.float() + 180.0, 360.0) - 180.0
    index = torch.full(a.shape, 1, dtype=torch.long, device=a.device)
    index[a.abs() <= config.front_threshold_deg] = 0
    index[a.abs() >= 180.0 - config.back_threshold_deg] = 2
    index[elevation_deg.float() > config.overhead_threshold_deg] = 3
    return index


def encode_text(tokenizer, text_encoder: torch.nn.Module, texts: list[str]) -> Tensor:
    """Last hidden states (N, S, D) of ``texts``, padded/truncated to the tokenizer's length S.

    Texts longer than S tokens (start and end tokens included) are truncated with a warning
    naming what was dropped.
    """
    max_length = int(tokenizer.model_max_length)
    for text in texts:
        ids = tokenizer(text, truncation=False, add_special_tokens=True, verbose=False).input_ids
        if len(ids) > max_length:
            kept = tokenizer.decode(ids[1 : max_length - 1])
            warnings.warn(
                f"prompt is {len(ids)} tokens; the text encoder reads {max_length}, so only "
                f"{kept!r} is used",
                stacklevel=3,
            )
    tokens = tokenizer(
        texts, padding="max_length", max_length=max_length, truncation=True, return_tensors="pt"
    )
    device = next(text_encoder.parameters()).device
    with torch.no_grad():
        return text_encoder(tokens.input_ids.to(device))[0].float()


@dataclass
class PromptEmbeddings:
    """Encoded prompt, its view-dependent variants and the negative prompt."""

    text: Tensor
    """(1, S, D) the prompt as given."""
    views: Tensor | None
    """(4, S, D) the prompt with each :class:`View` suffix, or None without view dependence."""
    uncond: Tensor
    """(1, S, D) the negative prompt."""
    config: PromptConfig
    """Thresholds that pick the view."""

    @classmethod
    def encode(
        cls, prompt: str, config: PromptConfig, tokenizer, text_encoder: torch.nn.Module
    ) -> PromptEmbeddings:
        """Encode ``prompt`` (ConfigError when empty) with every variant ``config`` asks for."""
        prompt = check_prompt(prompt)
        texts = [prompt, config.negative_prompt]
        if config.view_dependent:
            texts += [view_prompt(prompt, v) for v in View]
        emb = encode_text(tokenizer, text_encoder, texts)
        return cls(emb[:1], emb[2:] if config.view_dependent else None, emb[1:2], config)

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> PromptEmbeddings:
        views = self.views.to(device, dtype) if self.views is not None else None
        return PromptEmbeddings(
            self.text.to(device, dtype), views, self.uncond.to(device, dtype), self.config
        )

    def select(
        self,
        elevation_deg: Tensor | None,
        azimuth_deg: Tensor | None,
        batch: int,
        view_dependent: bool = True,
    ) -> tuple[Tensor, Tensor]:
        """(text, uncond), each (B, S, D), for B cameras (the view variant where enabled)."""
        if (
            view_dependent
            and self.views is not None
            and elevation_deg is not None
            and azimuth_deg is not None
        ):
            index = view_indices(elevation_deg, azimuth_deg, self.config).to(self.views.device)
            text = self.views[index]
        else:
            text = self.text.expand(batch, -1, -1)
        return text, self.uncond.expand(batch, -1, -1)
