"""CLIP score of rendered views and frames against the prompt (evaluation).

score = 100 · max(cos(E_image(x), E_text(prompt)), 0), the convention of torchmetrics'
CLIPScore (Hessel et al.'s CLIPScore uses 2.5 instead of 100), averaged over the images
given. Images are preprocessed as CLIP's image processor does — resize of the short side
(bicubic), center crop, normalization by the processor's mean and std — in torch, so any
(N, H, W, 3) batch in [0, 1] can be scored without PIL round trips. The sizes, mean and
std are read from the model's ``preprocessor_config.json``: transformers' image processor
itself is never built (without torchvision it warns on every load).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

from textmesh4d.errors import ConfigError, ModelNotAvailableError
from textmesh4d.guidance.models import CLIP_B32, is_random, resolve_folder
from textmesh4d.guidance.prompts import check_prompt


@dataclass
class CLIPScoreConfig:
    """Which CLIP model scores the renders."""

    model: str = CLIP_B32.id
    """Hub id or local folder of a transformers CLIPModel with its tokenizer and image processor."""


CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
"""CLIP's normalization mean (its image processor's default)."""
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
"""CLIP's normalization std."""


@dataclass(frozen=True)
class Preprocessing:
    """CLIP's image preprocessing constants, as a model's ``preprocessor_config.json`` gives them."""

    resize: int
    """Side the short edge is resized to (bicubic)."""
    crop: int
    """Side of the center crop."""
    mean: tuple[float, ...] = CLIP_MEAN
    """Per-channel mean subtracted after the crop."""
    std: tuple[float, ...] = CLIP_STD
    """Per-channel std divided by."""

    @classmethod
    def read(cls, folder: str | Path, default: int) -> Preprocessing:
        """From ``folder/preprocessor_config.json``; CLIP's defaults at side ``default`` when absent."""
        path = Path(folder) / "preprocessor_config.json"
        cfg = json.loads(path.read_text()) if path.exists() else {}

        def side(value, key: str) -> int:
            if isinstance(value, dict):
                value = value.get(key, value.get("height"))
            return int(value) if value else default

        crop = side(cfg.get("crop_size"), "height")
        return cls(
            resize=side(cfg.get("size"), "shortest_edge") if cfg.get("do_resize", True) else crop,
            crop=crop,
            mean=tuple(cfg.get("image_mean", CLIP_MEAN)),
            std=tuple(cfg.get("image_std", CLIP_STD)),
        )


def _features(output) -> Tensor:
    """Projected embeddings: a tensor (transformers 4) or the output's pooler_output (5)."""
    return output if isinstance(output, Tensor) else output.pooler_output


class CLIPScorer:
    """A CLIP model with its tokenizer and preprocessing constants."""

    def __init__(
        self,
        model,
        tokenizer,
        image_size: int,
        mean: tuple[float, ...],
        std: tuple[float, ...],
        random_weights: bool = False,
        resize: int | None = None,
    ) -> None:
        self.model = model.eval().requires_grad_(False)
        self.tokenizer = tokenizer
        self.image_size = int(image_size)
        self.resize = max(int(resize or image_size), self.image_size)  # the crop fits
        self.mean = torch.tensor(mean, dtype=torch.float32)
        self.std = torch.tensor(std, dtype=torch.float32)
        self.random_weights = random_weights

    @classmethod
    def load(cls, config: CLIPScoreConfig) -> CLIPScorer:
        """Load ``config.model`` from a local folder or the Hugging Face cache (never the network)."""
        from transformers import CLIPModel, CLIPTokenizer

        folder = resolve_folder(config.model, ("*.json", "*.txt", "*.safetensors", "*.bin"))
        try:
            model = CLIPModel.from_pretrained(folder)
            tokenizer = CLIPTokenizer.from_pretrained(folder)
            prep = Preprocessing.read(folder, model.config.vision_config.image_size)
        except (OSError, ValueError) as exc:
            raise ModelNotAvailableError(
                f"CLIP model {config.model} is incomplete at {folder} ({str(exc).splitlines()[0]}); "
                f"fetch it with: textmesh4d models download {config.model}"
            ) from exc
        return cls(model, tokenizer, prep.crop, prep.mean, prep.std, is_random(folder), prep.resize)

    def preprocess(self, images: Tensor) -> Tensor:
        """(N, 3, S, S) normalized CLIP input of images (N, H, W, 3) in [0, 1]."""
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ConfigError(f"CLIP score needs images (N,H,W,3), got {tuple(images.shape)}")
        x = images.permute(0, 3, 1, 2).float()
        h, w = x.shape[-2:]
        r, s = self.resize, self.image_size
        if min(h, w) != r:
            # the long side as CLIP's processor sizes it: truncated, not rounded
            size = (r, int(r * w / h)) if h <= w else (int(r * h / w), r)
            x = F.interpolate(
                x, size=size, mode="bicubic", align_corners=False, antialias=True
            ).clamp(0, 1)
        if x.shape[-2:] != (s, s):
            top, left = (x.shape[-2] - s) // 2, (x.shape[-1] - s) // 2
            x = x[..., top : top + s, left : left + s]
        mean, std = self.mean.to(x.device), self.std.to(x.device)
        return (x - mean[:, None, None]) / std[:, None, None]

    @torch.no_grad()
    def scores(self, images: Tensor, prompt: str) -> Tensor:
        """(N,) CLIP score of each image (N, H, W, 3) in [0, 1] against ``prompt``."""
        prompt = check_prompt(prompt)
        device = next(self.model.parameters()).device
        pixels = self.preprocess(images.to(device))
        tokens = self.tokenizer(
            [prompt], padding="max_length", truncation=True, return_tensors="pt"
        ).to(device)
        image_emb = F.normalize(
            _features(self.model.get_image_features(pixel_values=pixels)), dim=-1
        )
        text_emb = F.normalize(_features(self.model.get_text_features(**tokens)), dim=-1)
        return 100.0 * (image_emb @ text_emb.T).squeeze(-1).clamp_min(0.0)

    def score_run(self, frames: Tensor, prompt: str) -> dict:
        """Scores of renders (V, L, H, W, 3): V views × L frames; mean, per view, per frame."""
        if frames.ndim != 5:
            raise ConfigError(
                f"CLIP score of a run needs renders (V,L,H,W,3), got {tuple(frames.shape)}"
            )
        v, length = frames.shape[:2]
        s = self.scores(frames.reshape(v * length, *frames.shape[2:]), prompt).reshape(v, length)
        return {
            "clip_score": float(s.mean()),
            "per_view": s.mean(1).tolist(),
            "per_frame": s.mean(0).tolist(),
            "random_weights": self.random_weights,
        }
