"""Whether the VAE encoder's activations fit: the ``checkpoint_auto`` lever of the encode.

Activation checkpointing recomputes each image's encoder forward in the backward pass (one
forward more per image, the same values and gradients). It is needed only when the device
cannot hold the activations of every image with gradient until the backward: on an 80 GB
card the 4 SD views of a step (about 1.5 GiB each in fp16 at 512²) fit, on a 24 GB card
beside the weights and the UNet they may not. :func:`keep_activations` decides, from the
activation bytes of one image (counted once per architecture, size and dtype on the meta
device, :class:`~textmesh4d.flops.LiveBytes`) and the device's free memory now.
"""

from __future__ import annotations

import json
from functools import lru_cache

import torch

from textmesh4d.memory import meminfo_bytes

FREE_FRACTION = 0.5
"""Share of the free memory the kept activations may take (the UNet forward, the render
and the allocator's slack need the rest)."""


def free_memory_bytes(device: torch.device) -> int:
    """Free memory of ``device`` now: CUDA's free memory, or the CPU's available RAM."""
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    return meminfo_bytes("MemAvailable") or 0  # unknown: checkpoint


@lru_cache(maxsize=16)
def _image_activation_bytes(config_json: str, height: int, width: int, dtype_name: str) -> int:
    from diffusers import AutoencoderKL

    from textmesh4d.flops import vae_encode

    with torch.device("meta"):
        vae = AutoencoderKL.from_config(json.loads(config_json))
    dtype = getattr(torch, dtype_name)
    if dtype != torch.float32:  # diffusers warns about any .to(dtype), even a no-op
        vae = vae.to(dtype=dtype)
    vae.eval().requires_grad_(False)
    return vae_encode(vae, height, width).activation_bytes


def image_activation_bytes(vae: torch.nn.Module, height: int, width: int) -> int:
    """Bytes of encoder activations one ``height``×``width`` image keeps for its backward."""
    dtype = str(next(vae.parameters()).dtype).removeprefix("torch.")
    config = json.dumps(dict(vae.config), sort_keys=True, default=str)
    return _image_activation_bytes(config, height, width, dtype)


def keep_activations(vae: torch.nn.Module, images: torch.Tensor, with_grad: int) -> bool:
    """True when ``with_grad`` images of ``images`` (N,3,H,W)'s size fit in
    :data:`FREE_FRACTION` of the device's free memory with their activations kept."""
    need = with_grad * image_activation_bytes(vae, images.shape[-2], images.shape[-1])
    return need <= FREE_FRACTION * free_memory_bytes(images.device)
