"""The published prior architectures at full size with seeded random weights (``random``).

Every model is built from the real configuration files shipped in ``model_configs/``
(copies of the hub files; ``model_configs/SOURCES.md`` says where each came from):

- Stable Diffusion 2.1 base (SDS, VSD): UNet2DConditionModel 865,910,724 parameters,
  AutoencoderKL 83,653,863, CLIPTextModel (23 layers) 340,387,840, scaled-linear DDPM
  schedule, epsilon prediction;
- MVDream: the SD 2.1 base UNet plus the 16 → 1280 camera embedding
  (:func:`~textmesh4d.guidance.mvdream.build_mvdream_unet`'s layout), SD 2.1 base's VAE,
  text encoder and schedule;
- ZeroScope v2 576w / ModelScope t2v 1.7B (video SDS): UNet3DConditionModel
  1,411,233,860 parameters and the same VAE and text encoder. ZeroScope's tokenizer and
  scheduler files were not found; ModelScope's are used (ZeroScope is its fine-tune).

The tokenizer is CLIP's BPE (49,408 tokens) built from ``model_configs/clip_merges.txt.gz``,
which unpacks to Hugging Face's ``merges.txt`` of these repositories byte for byte; the
vocabulary follows from the merges by CLIP's rule (:func:`clip_vocabulary`).

Models are built on the ``meta`` device, materialized with ``to_empty`` and filled one
tensor at a time from one seeded CPU generator (:func:`init_random_`): an 865 M-parameter
UNet in a few seconds, the same weights for the same seed.
"""

from __future__ import annotations

import gzip
import json
from collections.abc import Callable
from pathlib import Path

import torch

from textmesh4d.errors import ConfigError
from textmesh4d.guidance.models import load_scheduler_values
from textmesh4d.guidance.score_distillation import DiffusionComponents
from textmesh4d.guidance.tiny import CAMERA_DIM, TinyKind, _byte_symbols

CONFIG_ROOT = Path(__file__).parent / "model_configs"
"""The shipped configuration files."""
SD21_BASE_CONFIGS = CONFIG_ROOT / "sd21-base"
ZEROSCOPE_CONFIGS = CONFIG_ROOT / "zeroscope-v2-576w"
MODELSCOPE_CONFIGS = CONFIG_ROOT / "modelscope-t2v-1.7b"
CLIP_MERGES = CONFIG_ROOT / "clip_merges.txt.gz"
"""CLIP's 48,894 BPE merges (Hugging Face merges.txt format, gzipped)."""
EMBEDDING_STD = 0.02
"""Standard deviation of random token and position embeddings (CLIP's own init)."""


def is_modelscope(model: str) -> bool:
    """Whether the video model id ``model`` names ModelScope T2V (else ZeroScope's shape)."""
    return "text-to-video-ms" in model or "modelscope" in model.lower()


def config_folders(kind: TinyKind, model: str = "") -> tuple[Path, Path]:
    """(folder of the UNet/VAE/text-encoder configs, folder of the tokenizer/scheduler configs)."""
    if kind is not TinyKind.VIDEO:
        return SD21_BASE_CONFIGS, SD21_BASE_CONFIGS
    if is_modelscope(model):
        return MODELSCOPE_CONFIGS, MODELSCOPE_CONFIGS
    return ZEROSCOPE_CONFIGS, MODELSCOPE_CONFIGS


def read_config(path: Path) -> dict:
    """A shipped JSON config (ConfigError if the package lacks it)."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"shipped model config {path} is unreadable ({exc})") from None


# ----------------------------------------------------------------------- tokenizer
def clip_merges() -> list[tuple[str, str]]:
    """CLIP's BPE merges in rank order (48,894 pairs)."""
    lines = gzip.decompress(CLIP_MERGES.read_bytes()).decode("utf-8").split("\n")
    return [tuple(line.split(" ")) for line in lines[1:] if line]


def clip_vocabulary(merges: list[tuple[str, str]]) -> dict[str, int]:
    """CLIP's token → id: the 256 byte symbols, the same with ``</w>``, one token per merge,
    then ``<|startoftext|>`` and ``<|endoftext|>`` (openai/CLIP simple_tokenizer.py)."""
    symbols = _byte_symbols()
    tokens = symbols + [s + "</w>" for s in symbols] + [a + b for a, b in merges]
    tokens += ["<|startoftext|>", "<|endoftext|>"]
    return {t: i for i, t in enumerate(tokens)}


def clip_tokenizer(folder: Path = SD21_BASE_CONFIGS):
    """CLIPTokenizer with CLIP's full vocabulary and the special tokens of ``folder``/tokenizer."""
    from transformers import CLIPTokenizer

    settings = read_config(folder / "tokenizer" / "tokenizer_config.json")
    special = read_config(folder / "tokenizer" / "special_tokens_map.json")

    def token(name: str) -> str:
        value = special.get(name, settings.get(name))
        return value["content"] if isinstance(value, dict) else value

    merges = clip_merges()
    return CLIPTokenizer(
        vocab=clip_vocabulary(merges),
        merges=merges,
        unk_token=token("unk_token"),
        bos_token=token("bos_token"),
        eos_token=token("eos_token"),
        pad_token=token("pad_token"),
        model_max_length=int(settings.get("model_max_length", 77)),
    )


# ----------------------------------------------------------------------- weights
@torch.no_grad()
def init_random_(module: torch.nn.Module, generator: torch.Generator) -> torch.nn.Module:
    """Fill every parameter of ``module`` in place, in named order, from ``generator``.

    Biases 0, other 1-D weights (norms) 1, embedding tables N(0, 0.02²), matrices and
    convolution kernels U(−1/√fan_in, 1/√fan_in) (PyTorch's default bound for Linear and
    Conv). Buffers named ``position_ids`` become 0..n−1; any other buffer is an error.
    """
    embeddings = {id(m.weight) for m in module.modules() if isinstance(m, torch.nn.Embedding)}
    for name, p in module.named_parameters():
        if name.endswith("bias"):
            p.zero_()
        elif p.ndim == 1:
            p.fill_(1.0)
        elif id(p) in embeddings:
            p.normal_(0.0, EMBEDDING_STD, generator=generator)
        else:
            bound = (p.shape[1:].numel()) ** -0.5
            p.uniform_(-bound, bound, generator=generator)
    for name, b in module.named_buffers():
        if name.split(".")[-1] != "position_ids":
            raise ConfigError(f"random weights: no rule for buffer {name}")
        b.copy_(torch.arange(b.shape[-1]).expand_as(b))
    return module


def materialize(
    build, seed: int, dtype: torch.dtype, device: torch.device | str
) -> torch.nn.Module:
    """``build()`` run on the meta device, filled by :func:`init_random_` with ``seed`` on the
    CPU, cast to ``dtype`` and moved to ``device``."""
    with torch.device("meta"):
        module = build()
    module = module.to_empty(device="cpu")
    init_random_(module, torch.Generator().manual_seed(seed))
    if dtype != torch.float32:  # diffusers' .to warns about any dtype given, even fp32
        module = module.to(dtype=dtype)
    return module.to(device=device)


def unet_config(kind: TinyKind, folder: Path) -> dict:
    """The UNet config of ``kind`` (MVDream: SD 2.1 base's plus the 16-dim camera embedding)."""
    config = read_config(folder / "unet" / "config.json")
    if kind is TinyKind.MVDREAM:
        config.update(
            class_embed_type="projection", projection_class_embeddings_input_dim=CAMERA_DIM
        )
    return config


def model_factories(kind: TinyKind, model: str = "") -> dict[str, Callable[[], torch.nn.Module]]:
    """name → constructor (no weights filled) of the UNet, VAE and text encoder of ``kind``.

    Run under ``torch.device("meta")`` they build the full-size modules without memory,
    e.g. to count parameters.
    """
    from diffusers import AutoencoderKL, UNet2DConditionModel, UNet3DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    folder, _ = config_folders(kind, model)
    unet = unet_config(kind, folder)
    unet_class = (
        UNet3DConditionModel if "3D" in unet.get("_class_name", "") else UNet2DConditionModel
    )
    vae = read_config(folder / "vae" / "config.json")
    text = CLIPTextConfig.from_dict(read_config(folder / "text_encoder" / "config.json"))
    return {
        "unet": lambda: unet_class.from_config(unet),
        "vae": lambda: AutoencoderKL.from_config(vae),
        "text_encoder": lambda: CLIPTextModel(text),
    }


def random_components(
    kind: TinyKind,
    seed: int = 0,
    *,
    model: str = "",
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> DiffusionComponents:
    """Full-size components of ``kind``'s published architecture with random weights.

    ``model`` (the prior config's hub id) picks ModelScope's configs over ZeroScope's for a
    ModelScope id. The UNet, VAE and text encoder draw from seeds ``seed``, ``seed + 1``,
    ``seed + 2``, so each is the same for the same seed whichever others are built.
    """
    folder, aux = config_folders(kind, model)
    build = model_factories(kind, model)
    unet = materialize(build["unet"], seed, dtype, device)
    vae = materialize(build["vae"], seed + 1, dtype, device)
    # fp32 whatever ``dtype``, as the pretrained loader keeps it
    text_encoder = materialize(build["text_encoder"], seed + 2, torch.float32, device)
    alphas_cumprod, prediction_type = load_scheduler_values(aux)
    return DiffusionComponents(
        unet=unet,
        vae=vae,
        alphas_cumprod=alphas_cumprod,
        prediction_type=prediction_type,
        tokenizer=clip_tokenizer(aux),
        text_encoder=text_encoder,
        source=f"random weights, {folder.name} architecture ({kind.value}, seed {seed})",
        random_weights=True,
    )
