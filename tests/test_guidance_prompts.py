"""Prompt handling: view suffixes, negative prompts, the 77-token limit, empty prompts."""

from __future__ import annotations

import pytest
import torch

from textmesh4d.errors import ConfigError
from textmesh4d.guidance.prompts import (
    PromptConfig,
    PromptEmbeddings,
    View,
    encode_text,
    view_indices,
    view_prompt,
)
from textmesh4d.guidance.tiny import tiny_text_encoder, tiny_tokenizer


@pytest.fixture(scope="module")
def text_model():
    tok = tiny_tokenizer()
    torch.manual_seed(0)
    return tok, tiny_text_encoder(len(tok)).eval()


def test_view_by_azimuth_and_elevation():
    cfg = PromptConfig()
    elevation = torch.tensor([0.0, 10.0, 0.0, 0.0, 0.0, 70.0, 0.0])
    azimuth = torch.tensor([0.0, 44.0, 90.0, -100.0, 180.0, 180.0, -150.0])
    names = [list(View)[i].value for i in view_indices(elevation, azimuth, cfg)]
    assert names == ["front", "front", "side", "side", "back", "overhead", "back"]
    assert view_prompt("a cat", View.SIDE) == "a cat, side view"


def test_embeddings_follow_the_camera_and_the_negative_prompt(text_model):
    tok, enc = text_model
    emb = PromptEmbeddings.encode("  a cat ", PromptConfig(negative_prompt="blurry"), tok, enc)
    direct = encode_text(tok, enc, ["a cat, back view", "blurry", "a cat"])
    text, uncond = emb.select(torch.tensor([0.0]), torch.tensor([180.0]), 1)
    assert torch.allclose(text[0], direct[0], atol=1e-6)
    assert torch.allclose(uncond[0], direct[1], atol=1e-6)
    plain, _ = emb.select(torch.tensor([0.0]), torch.tensor([180.0]), 1, view_dependent=False)
    assert torch.allclose(plain[0], direct[2], atol=1e-6)
    assert text.shape == (1, 77, 32)


def test_long_prompt_is_truncated_with_a_warning(text_model):
    tok, enc = text_model
    long = "a red fox " * 20  # one token per character in the tiny vocabulary: > 77
    with pytest.warns(UserWarning, match="text encoder reads 77"):
        emb = encode_text(tok, enc, [long])
    # truncation keeps the start token and the first 75 tokens, then the end token
    ids = tok(long, verbose=False).input_ids
    kept = torch.tensor([ids[:76] + [ids[-1]]])
    with torch.no_grad():
        assert torch.allclose(emb, enc(kept)[0], atol=1e-6)


@pytest.mark.parametrize("prompt", ["", "   "])
def test_empty_prompt_is_an_error(text_model, prompt):
    tok, enc = text_model
    with pytest.raises(ConfigError, match="empty"):
        PromptEmbeddings.encode(prompt, PromptConfig(), tok, enc)
