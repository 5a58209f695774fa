"""Attention in the order of operations of the original latent-diffusion (ldm) code.

``AttentionBackend.MATH`` computes softmax(q·kᵀ·scale)·v with the heads folded into the
batch, q and k in float32 and the logits scaled after the product, as ldm's
``CrossAttention`` does (MVDream's UNet without xformers). On the CPU it reproduces that
code bit for bit, where torch's fused SDPA kernels round differently (about 1e-7 relative
in a UNet's output, 6e-6 absolute on the tiny MVDream reference). It stores the full
attention matrix, so it is slower and needs more memory than SDPA: a parity option, not
a default.
"""

from __future__ import annotations

import torch
from torch import Tensor


def math_attention(q: Tensor, k: Tensor, v: Tensor, heads: int, scale: float) -> Tensor:
    """Attention (B, N, H·D) of q (B, N, H·D) over k, v (B, M, H·D) with ``heads`` heads.

    Logits q·kᵀ (in float32) times ``scale``, softmax over M, then times v; the result has
    v's dtype.
    """
    b, n, inner = q.shape
    d = inner // heads

    def split(x: Tensor) -> Tensor:  # (B, L, H·D) → (B·H, L, D)
        return (
            x.reshape(x.shape[0], x.shape[1], heads, d)
            .permute(0, 2, 1, 3)
            .reshape(-1, x.shape[1], d)
        )

    q, k, v = split(q), split(k), split(v)
    sim = torch.einsum("bid,bjd->bij", q.float(), k.float()) * scale
    out = torch.einsum("bij,bjd->bid", sim.softmax(dim=-1).to(v.dtype), v)
    return out.reshape(b, heads, n, d).permute(0, 2, 1, 3).reshape(b, n, inner)


class MathAttnProcessor:
    """diffusers attention processor computing :func:`math_attention` (no mask, no norms
    other than the layer's optional cross-attention norm)."""

    def __call__(
        self,
        attn,
        hidden_states: Tensor,
        encoder_hidden_states: Tensor | None = None,
        attention_mask=None,
        temb=None,
        **kwargs,
    ) -> Tensor:
        residual = hidden_states
        shape = hidden_states.shape
        if hidden_states.ndim == 4:  # (B, C, H, W) layers: attend over the pixels
            hidden_states = hidden_states.flatten(2).transpose(1, 2)
        if attn.group_norm is not None:
            hidden_states = attn.group_norm(hidden_states.transpose(1, 2)).transpose(1, 2)
        context = hidden_states if encoder_hidden_states is None else encoder_hidden_states
        if encoder_hidden_states is not None and attn.norm_cross:
            context = attn.norm_encoder_hidden_states(context)
        out = math_attention(
            attn.to_q(hidden_states), attn.to_k(context), attn.to_v(context), attn.heads, attn.scale
        )
        out = attn.to_out[1](attn.to_out[0](out))
        if len(shape) == 4:
            out = out.transpose(1, 2).reshape(shape)
        if attn.residual_connection:
            out = out + residual
        return out / attn.rescale_output_factor
