"""Tiny random-weight models with the architectures of the real priors, built from config.

The same diffusers/transformers classes as the published models — UNet2DConditionModel,
UNet3DConditionModel, AutoencoderKL, CLIPTextModel, CLIPModel and a CLIP BPE tokenizer —
with a few channels and layers, so every code path of the priors runs on a CPU in
milliseconds. Their outputs are meaningless: guidances built on them report
``uses_random_weights = True``. Used by the tests and the ``cpu-tiny`` preset.

:func:`save_tiny_pipeline` writes them in the diffusers folder layout
(``model_index.json``, ``unet/``, ``vae/``, ``text_encoder/``, ``tokenizer/``,
``scheduler/``) with a marker file that makes the loader report random weights too.
"""

from __future__ import annotations

import enum
import json
from pathlib import Path

from textmesh4d.fileio import atomic_dir
from textmesh4d.guidance.score_distillation import DiffusionComponents, seeded

#: File in a saved tiny model folder marking its weights as random.
RANDOM_WEIGHTS_MARKER = "textmesh4d-random-weights.json"

TINY_TEXT_DIM = 32
"""Hidden size of the tiny text encoder (the UNets' cross-attention width)."""
CAMERA_DIM = 16
"""Flattened 4×4 camera matrix fed to camera embeddings (MVDream, VSD's LoRA)."""


class TinyKind(enum.Enum):
    """Which prior's architecture a tiny pipeline has."""

    SD = "sd"
    """Stable Diffusion: UNet2DConditionModel."""
    MVDREAM = "mvdream"
    """MVDream: UNet2DConditionModel with a 16 → 1280-style camera embedding."""
    VIDEO = "video"
    """ZeroScope / ModelScope: UNet3DConditionModel."""


def _byte_symbols() -> list[str]:
    """The 256 printable stand-ins of byte values used by GPT-2/CLIP byte-level BPE."""
    keep = (
        list(range(ord("!"), ord("~") + 1))
        + list(range(ord("¡"), ord("¬") + 1))
        + list(range(ord("®"), ord("ÿ") + 1))
    )
    codes, extra = keep[:], 0
    for b in range(256):
        if b not in keep:
            codes.append(256 + extra)
            extra += 1
    return [chr(c) for c in codes]


def tiny_tokenizer(model_max_length: int = 77):
    """A CLIP BPE tokenizer with a byte-level vocabulary (516 tokens) written in code.

    Every byte, alone and word-final (``</w>``), plus a few merges and the start/end tokens:
    any text tokenizes (mostly one token per character), so long prompts reach the
    77-token limit quickly.
    """
    from transformers import CLIPTokenizer

    symbols = _byte_symbols()
    vocab = {s: i for i, s in enumerate(symbols)}
    vocab.update({s + "</w>": len(symbols) + i for i, s in enumerate(symbols)})
    merges = [("t", "h"), ("th", "e</w>")]
    for a, b in merges:
        vocab.setdefault(a + b, len(vocab))
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    return CLIPTokenizer(vocab=vocab, merges=merges, model_max_length=model_max_length)


def _text_config(vocab_size: int, hidden: int = TINY_TEXT_DIM):
    from transformers import CLIPTextConfig

    return CLIPTextConfig(
        vocab_size=vocab_size,
        hidden_size=hidden,
        intermediate_size=2 * hidden,
        num_hidden_layers=2,
        num_attention_heads=4,
        max_position_embeddings=77,
        projection_dim=hidden,
        bos_token_id=vocab_size - 2,
        eos_token_id=vocab_size - 1,
        pad_token_id=vocab_size - 1,
    )


def tiny_text_encoder(vocab_size: int):
    """A 2-layer CLIPTextModel of width 32."""
    from transformers import CLIPTextModel

    return CLIPTextModel(_text_config(vocab_size))


def tiny_vae():
    """An AutoencoderKL with 2 levels (8, 16 channels): 4 latent channels, scale factor 2."""
    from diffusers import AutoencoderKL

    return AutoencoderKL(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D", "DownEncoderBlock2D"),
        up_block_types=("UpDecoderBlock2D", "UpDecoderBlock2D"),
        block_out_channels=(8, 16),
        layers_per_block=1,
        latent_channels=4,
        norm_num_groups=8,
        sample_size=16,
        scaling_factor=0.18215,
    )


def tiny_unet2d(camera_dim: int | None = None):
    """A UNet2DConditionModel with levels (32, 64), one layer each, attention on level 0.

    ``camera_dim`` adds MVDream's camera embedding: Linear(camera_dim → 4·32), SiLU,
    Linear, added to the time embedding (diffusers' ``class_embed_type="projection"``).
    """
    from diffusers import UNet2DConditionModel

    extra = {}
    if camera_dim is not None:
        extra = {
            "class_embed_type": "projection",
            "projection_class_embeddings_input_dim": camera_dim,
        }
    return UNet2DConditionModel(
        sample_size=8,
        in_channels=4,
        out_channels=4,
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
        block_out_channels=(32, 64),
        layers_per_block=1,
        norm_num_groups=8,
        cross_attention_dim=TINY_TEXT_DIM,
        attention_head_dim=(2, 4),
        use_linear_projection=True,
        **extra,
    )


def tiny_unet3d():
    """A UNet3DConditionModel with levels (32, 64), one layer each, attention on level 0."""
    from diffusers import UNet3DConditionModel

    return UNet3DConditionModel(
        sample_size=8,
        in_channels=4,
        out_channels=4,
        down_block_types=("CrossAttnDownBlock3D", "DownBlock3D"),
        up_block_types=("UpBlock3D", "CrossAttnUpBlock3D"),
        block_out_channels=(32, 64),
        layers_per_block=1,
        norm_num_groups=8,
        cross_attention_dim=TINY_TEXT_DIM,
        attention_head_dim=8,
    )


def tiny_scheduler():
    """The real schedule (scaled_linear 0.00085–0.012, 1000 steps, epsilon) as a DDPMScheduler."""
    from diffusers import DDPMScheduler

    return DDPMScheduler(
        num_train_timesteps=1000,
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule="scaled_linear",
        prediction_type="epsilon",
        clip_sample=False,
    )


def tiny_components(kind: TinyKind, seed: int = 0) -> DiffusionComponents:
    """Random tiny components of ``kind``'s architecture, the same for the same ``seed``."""
    with seeded(seed):
        tokenizer = tiny_tokenizer()
        text_encoder = tiny_text_encoder(len(tokenizer))
        vae = tiny_vae()
        if kind is TinyKind.VIDEO:
            unet = tiny_unet3d()
        else:
            unet = tiny_unet2d(CAMERA_DIM if kind is TinyKind.MVDREAM else None)
    scheduler = tiny_scheduler()
    return DiffusionComponents(
        unet=unet,
        vae=vae,
        alphas_cumprod=scheduler.alphas_cumprod.float(),
        prediction_type=scheduler.config.prediction_type,
        tokenizer=tokenizer,
        text_encoder=text_encoder,
        source=f"tiny random {kind.value} (seed {seed})",
        random_weights=True,
    )


def save_tiny_pipeline(
    folder: str | Path, kind: TinyKind, seed: int = 0, force: bool = False
) -> Path:
    """Write tiny random components in the diffusers folder layout; return ``folder``."""
    from diffusers import UNet3DConditionModel

    parts = tiny_components(kind, seed)
    scheduler = tiny_scheduler()
    unet_class = (
        "UNet3DConditionModel"
        if isinstance(parts.unet, UNet3DConditionModel)
        else "UNet2DConditionModel"
    )
    index = {
        "_class_name": "TextToVideoSDPipeline"
        if kind is TinyKind.VIDEO
        else "StableDiffusionPipeline",
        "scheduler": ["diffusers", "DDPMScheduler"],
        "text_encoder": ["transformers", "CLIPTextModel"],
        "tokenizer": ["transformers", "CLIPTokenizer"],
        "unet": ["diffusers", unet_class],
        "vae": ["diffusers", "AutoencoderKL"],
    }
    with atomic_dir(folder, force=force) as tmp:
        parts.unet.save_pretrained(tmp / "unet")
        parts.vae.save_pretrained(tmp / "vae")
        parts.text_encoder.save_pretrained(tmp / "text_encoder")
        parts.tokenizer.save_pretrained(tmp / "tokenizer")
        scheduler.save_pretrained(tmp / "scheduler")
        (tmp / "model_index.json").write_text(json.dumps(index, indent=2) + "\n", encoding="utf-8")
        (tmp / RANDOM_WEIGHTS_MARKER).write_text(
            json.dumps({"random_weights": True, "kind": kind.value, "seed": seed}) + "\n",
            encoding="utf-8",
        )
    return Path(folder)


def tiny_clip(seed: int = 0):
    """(CLIPModel, tokenizer): a tiny random CLIP (32-px images, 8-px patches, width 32)."""
    from transformers import CLIPConfig, CLIPModel, CLIPVisionConfig

    with seeded(seed):
        tokenizer = tiny_tokenizer()
        vision = CLIPVisionConfig(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=4,
            image_size=32,
            patch_size=8,
            projection_dim=TINY_TEXT_DIM,
        )
        config = CLIPConfig(
            text_config=_text_config(len(tokenizer)).to_dict(),
            vision_config=vision.to_dict(),
            projection_dim=TINY_TEXT_DIM,
        )
        model = CLIPModel(config)
    return model.eval(), tokenizer


def save_tiny_clip(folder: str | Path, seed: int = 0, force: bool = False) -> Path:
    """Write a tiny random CLIP (model, tokenizer, image processor) as one transformers folder."""
    from textmesh4d.guidance.clip_score import CLIP_MEAN, CLIP_STD

    model, tokenizer = tiny_clip(seed)
    # the image processor's config as transformers writes it (building the processor itself
    # warns without torchvision)
    processor = {
        "image_processor_type": "CLIPImageProcessor",
        "size": {"shortest_edge": 32},
        "crop_size": {"height": 32, "width": 32},
        "do_resize": True,
        "do_center_crop": True,
        "do_rescale": True,
        "rescale_factor": 1 / 255,
        "do_normalize": True,
        "do_convert_rgb": True,
        "resample": 3,
        "image_mean": list(CLIP_MEAN),
        "image_std": list(CLIP_STD),
    }
    with atomic_dir(folder, force=force) as tmp:
        model.save_pretrained(tmp)
        tokenizer.save_pretrained(tmp)
        (tmp / "preprocessor_config.json").write_text(json.dumps(processor, indent=2) + "\n")
        (tmp / RANDOM_WEIGHTS_MARKER).write_text(
            json.dumps({"random_weights": True, "seed": seed}) + "\n"
        )
    return Path(folder)
