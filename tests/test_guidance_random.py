"""The ``random`` weight source, the shared loading config and the paper-scale presets.

Full-size models are built on the meta device (no memory) to check their architecture
against the parameter counts of model_configs/SOURCES.md; the one real build is the VAE
(83.7 M parameters, about a second). Set TEXTMESH4D_FULL_SIZE=1 to also build and run a
full-size MVDream prior (about 4 GiB, a minute on two cores).
"""

from __future__ import annotations

import gzip
import hashlib
import json
import mmap
import os
import weakref

import pytest
import torch
from typer.testing import CliRunner

from textmesh4d.cli import app
from textmesh4d.config import apply_overrides, from_dict, to_dict
from textmesh4d.errors import ConfigError
from textmesh4d.guidance.loading import ModelLoadingConfig
from textmesh4d.guidance.mvdream import MVDreamConfig
from textmesh4d.guidance.presets import get_preset, preset_models
from textmesh4d.guidance.random_weights import (
    CLIP_MERGES,
    SD21_BASE_CONFIGS,
    clip_tokenizer,
    config_folders,
    init_random_,
    materialize,
    model_factories,
    random_components,
)
from textmesh4d.guidance.registry import required_models
from textmesh4d.guidance.score_distillation import Precision, WeightSource
from textmesh4d.guidance.sds import SDSConfig
from textmesh4d.guidance.tiny import TinyKind
from textmesh4d.guidance.video import VideoSDSConfig
from textmesh4d.memory import PhaseMemory
from textmesh4d.pipeline import PipelineConfig, resolve_config

# model_configs/SOURCES.md, "Parameter counts"
SD_UNET, UNET3D, VAE, TEXT_ENCODER = 865_910_724, 1_411_233_860, 83_653_863, 340_387_840
# MVDream's camera embedding: Linear(16 → 1280), SiLU, Linear(1280 → 1280)
CAMERA_EMBEDDING = 16 * 1280 + 1280 + 1280 * 1280 + 1280


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize(
    ("kind", "model", "unet"),
    [
        (TinyKind.SD, "", SD_UNET),
        (TinyKind.MVDREAM, "", SD_UNET + CAMERA_EMBEDDING),
        (TinyKind.VIDEO, "cerspense/zeroscope_v2_576w", UNET3D),
        (TinyKind.VIDEO, "ali-vilab/text-to-video-ms-1.7b", UNET3D),
    ],
)
def test_full_size_architectures_have_the_published_parameter_counts(kind, model, unet):
    with torch.device("meta"):
        models = {name: build() for name, build in model_factories(kind, model).items()}
    assert _count(models["unet"]) == unet
    assert _count(models["vae"]) == VAE
    assert _count(models["text_encoder"]) == TEXT_ENCODER
    assert models["text_encoder"].config.num_hidden_layers == 23
    if kind is TinyKind.MVDREAM:
        assert models["unet"].config.class_embed_type == "projection"
        assert models["unet"].config.projection_class_embeddings_input_dim == 16
    if kind is TinyKind.VIDEO:
        assert type(models["unet"]).__name__ == "UNet3DConditionModel"


def test_zeroscope_takes_modelscope_tokenizer_and_scheduler():
    folder, aux = config_folders(TinyKind.VIDEO, "cerspense/zeroscope_v2_576w")
    assert folder.name == "zeroscope-v2-576w" and aux.name == "modelscope-t2v-1.7b"
    assert not (folder / "tokenizer").exists() and (aux / "scheduler").is_dir()


def test_shipped_merges_are_hugging_face_merges_txt_byte_for_byte():
    data = gzip.decompress(CLIP_MERGES.read_bytes())
    blob = hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()
    # the git blob of merges.txt in the SD 2.1 base and ModelScope repositories (SOURCES.md)
    assert (len(data), blob) == (524_619, "76e821f1b6f0a9709293c3b6b51ed90980b3166b")


def test_clip_tokenizer_gives_clip_ids():
    tok = clip_tokenizer(SD21_BASE_CONFIGS)
    assert len(tok) == 49408
    # openai/CLIP's well-known encoding of this prompt
    assert tok("a photo of a cat").input_ids == [49406, 320, 1125, 539, 320, 2368, 49407]
    assert tok("A Photo of a CAT").input_ids == [49406, 320, 1125, 539, 320, 2368, 49407]
    assert tok.convert_ids_to_tokens([320, 1125, 2368]) == ["a</w>", "photo</w>", "cat</w>"]
    # SD 2.x pads with "!" (id 0), as special_tokens_map.json says
    padded = tok("a cat", padding="max_length", max_length=tok.model_max_length).input_ids
    assert tok.model_max_length == 77 and padded[:5] == [49406, 320, 2368, 49407, 0]
    assert len(padded) == 77


def test_init_random_is_seeded_and_follows_its_rules():
    def build():
        return torch.nn.Sequential(
            torch.nn.Embedding(50, 8), torch.nn.Linear(400, 300), torch.nn.LayerNorm(300)
        )

    a = materialize(build, 3, torch.float32, "cpu")
    b = materialize(build, 3, torch.float32, "cpu")
    c = materialize(build, 4, torch.float32, "cpu")
    for (name, x), y, z in zip(
        a.state_dict().items(), b.state_dict().values(), c.state_dict().values()
    ):
        assert torch.equal(x, y), name
        if name.endswith("0.weight") or name.endswith("1.weight"):
            assert not torch.equal(x, z), name
    weight = a[1].weight
    bound = 400**-0.5
    assert weight.abs().max() <= bound
    # U(-b, b) has standard deviation b/√3; 120k draws put the estimate within 1 %
    assert abs(float(weight.detach().std()) / (bound / 3**0.5) - 1.0) < 0.01
    assert abs(float(a[0].weight.detach().std()) / 0.02 - 1.0) < 0.05
    assert torch.equal(a[1].bias, torch.zeros(300)) and torch.equal(a[2].weight, torch.ones(300))
    assert a[2].bias.abs().sum() == 0


def test_init_random_sets_position_ids_and_refuses_unknown_buffers():
    module = torch.nn.Module()
    module.register_buffer("position_ids", torch.empty(1, 77, dtype=torch.long))
    init_random_(module, torch.Generator().manual_seed(0))
    assert torch.equal(module.position_ids[0], torch.arange(77))
    module.register_buffer("running_mean", torch.empty(3))
    with pytest.raises(ConfigError, match="running_mean"):
        init_random_(module, torch.Generator().manual_seed(0))


def test_random_vae_is_built_full_size_and_encodes():
    build = model_factories(TinyKind.SD)["vae"]
    vae = materialize(build, 1, torch.float32, "cpu")
    assert _count(vae) == VAE
    again = materialize(build, 1, torch.float32, "cpu")
    assert all(torch.equal(x, y) for x, y in zip(vae.parameters(), again.parameters()))
    with torch.no_grad():
        latents = vae.encode(torch.rand(1, 3, 32, 32) * 2 - 1).latent_dist.mean
    assert latents.shape == (1, 4, 4, 4) and torch.isfinite(latents).all()


@pytest.mark.skipif(
    not os.environ.get("TEXTMESH4D_FULL_SIZE"),
    reason="opt-in: builds a full-size MVDream prior (set TEXTMESH4D_FULL_SIZE=1)",
)
def test_full_size_random_mvdream_scores_four_views():
    from textmesh4d.guidance.base import GuidanceInput
    from textmesh4d.guidance.registry import build_guidance

    config = MVDreamConfig(weights=WeightSource.RANDOM, precision=Precision.FP32)
    config.vae.chunk_size, config.vae.checkpoint = 1, True
    guidance = build_guidance(config, "a panda dancing")
    assert guidance.uses_random_weights and guidance.describe()["random_weights"]
    assert _count(guidance.components.unet) == SD_UNET + CAMERA_EMBEDDING
    assert guidance.components.text_encoder is None  # freed once the prompt is encoded
    proposal = guidance.propose_cameras(0, 4)
    frames = torch.rand(4, 1, 64, 64, 3, requires_grad=True)
    out = guidance(GuidanceInput(frames, proposal.cameras, 0, 1))
    out.loss.backward()
    assert torch.isfinite(frames.grad).all() and frames.grad.abs().sum() > 0


def test_random_components_describe_random_weights(monkeypatch):
    """random_components builds the three parts from seeds seed, seed+1, seed+2."""
    seeds = []

    def fake(build, seed, dtype, device):
        seeds.append(seed)
        return torch.nn.Linear(1, 1)

    monkeypatch.setattr("textmesh4d.guidance.random_weights.materialize", fake)
    parts = random_components(TinyKind.SD, 5)
    assert seeds == [5, 6, 7]
    assert parts.random_weights and "random weights" in parts.source
    assert parts.prediction_type == "epsilon" and parts.alphas_cumprod.shape == (1000,)


# ----------------------------------------------------------------------- presets
def _leaves(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
    return out


def test_paper_rehearsal_is_paper_with_random_weights():
    paper = _leaves(to_dict(resolve_config("paper", prompt="a panda")))
    rehearsal = _leaves(to_dict(resolve_config("paper-rehearsal", prompt="a panda")))
    differ = {k for k in paper if paper[k] != rehearsal[k]}
    assert differ == {
        "preset",
        "priors.name",
        *(f"priors.{p}.loading.weights" for p in ("mvdream", "sds", "vsd", "video")),
    }
    assert {rehearsal[f"priors.{p}.loading.weights"] for p in ("mvdream", "sds", "video")} == {
        "random"
    }
    preset = get_preset("paper-rehearsal")
    assert preset_models(preset) == [] and required_models(preset.video) == []
    info = preset.describe()
    assert info["random_weights"] is True and info["weights"] == ["random"]
    assert "full-size random" in info["note"]
    assert get_preset("paper").describe()["random_weights"] is False


def test_paper_lowvram_turns_on_the_memory_levers_only():
    paper = _leaves(to_dict(resolve_config("paper", prompt="a panda")))
    low = _leaves(to_dict(resolve_config("paper-lowvram", prompt="a panda")))
    differ = {k for k in paper if paper[k] != low[k]}
    assert differ == {"preset", "priors.name", "priors.video.vae.frames_with_grad"}
    assert low["priors.video.vae.frames_with_grad"] == 4
    for prior in ("mvdream", "sds", "vsd", "video"):
        assert low[f"priors.{prior}.vae.chunk_size"] == 1
        assert low[f"priors.{prior}.vae.checkpoint"] is True
        assert low[f"priors.{prior}.loading.attention"] == "sdpa"
    assert preset_models(get_preset("paper-lowvram")) == preset_models(get_preset("paper"))


def test_models_check_of_paper_rehearsal_needs_nothing():
    result = CliRunner().invoke(app, ["models", "check", "--preset", "paper-rehearsal"])
    assert result.exit_code == 0, result.output
    assert "needs no downloaded models" in result.output


# ----------------------------------------------------------------------- old keys
def test_old_flat_loading_keys_still_work():
    cfg = resolve_config(
        "paper",
        prompt="a panda",
        overrides=["priors.sds.weights=tiny-random", "priors.video.precision=fp16"],
    )
    assert cfg.priors.sds.loading.weights is WeightSource.TINY_RANDOM
    assert cfg.priors.video.loading.precision is Precision.FP16
    assert cfg.priors.video.precision is Precision.FP16  # attribute alias
    new = resolve_config("paper", prompt="a panda", overrides=["priors.sds.loading.weights=random"])
    assert new.priors.sds.weights is WeightSource.RANDOM
    with pytest.raises(ConfigError, match="unknown config key"):
        resolve_config("paper", prompt="a panda", overrides=["priors.sds.wieghts=random"])
    # constructor keywords and assignment
    sds = SDSConfig(weights=WeightSource.RANDOM, precision=Precision.BF16, resolution=64)
    assert sds.loading == ModelLoadingConfig(WeightSource.RANDOM, Precision.BF16)
    sds.attention = "xformers"
    assert sds.loading.attention == "xformers"


def test_config_json_with_the_old_flat_keys_loads():
    data = to_dict(resolve_config("cpu-tiny", prompt="a panda"))
    video = data["priors"]["video"]
    loading = video.pop("loading")
    video.update(loading)  # the layout before ModelLoadingConfig
    assert "weights" in video and "loading" not in video
    cfg = from_dict(PipelineConfig, json.loads(json.dumps(data)))
    assert cfg.priors.video.loading.weights is WeightSource.TINY_RANDOM
    assert cfg.priors.video.loading.precision is Precision.FP32
    assert isinstance(cfg.priors.video, VideoSDSConfig)
    assert apply_overrides(cfg, ["priors.video.weights=random"]).priors.video.weights.is_random


# ----------------------------------------------------------------------- memory
def test_phase_memory_reports_each_phase_peak():
    memory = PhaseMemory("cpu")
    memory.start("big")
    # 256 MiB of fresh anonymous pages, every page written (a tensor could come from heap
    # pages an earlier test left resident, and then not raise the peak at all)
    block = mmap.mmap(-1, 256 * 2**20)
    for offset in range(0, len(block), mmap.PAGESIZE):
        block[offset] = 1
    block.close()
    memory.start("small")
    memory.stop()
    big, small = memory.phases["big"], memory.phases["small"]
    if big["since"] == "phase start":
        assert big["peak_rss_mib"] - small["peak_rss_mib"] > 200
    assert memory.process_peak_bytes() >= big["peak_rss_mib"] * 2**20 - 1


def test_pipeline_releases_static_priors_before_building_the_video_prior(tmp_path, monkeypatch):
    from textmesh4d.guidance import registry
    from textmesh4d.pipeline import generate

    built = []
    alive_at_video = []
    real = registry.build_guidance

    def tracking(config, prompt, *, device=None):
        if isinstance(config, VideoSDSConfig):
            gc_collect()
            alive_at_video.extend(ref() is not None for ref in built)
        guidance = real(config, prompt, device=device)
        built.append(weakref.ref(guidance.components.unet))
        return guidance

    def gc_collect():
        import gc

        gc.collect()

    monkeypatch.setattr(registry, "build_guidance", tracking)
    cfg = resolve_config(
        "cpu-tiny", prompt="a panda", overrides=["dynamic.steps=1", "export.formats=glb"]
    )
    result = generate(cfg, tmp_path / "run", progress=False)
    assert alive_at_video == [False, False]  # MVDream's and SD's UNets were freed
    phases = result.metrics["peak_memory"]["phases"]
    for name in ("setup", "static/neus", "static/refine", "dynamic/build", "dynamic", "export"):
        assert phases[name]["peak_rss_mib"] > 0, name
