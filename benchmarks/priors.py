"""Time one optimization step of each prior, with peak memory, on the device present.

    PYTHONPATH=src .venv/bin/python benchmarks/priors.py              # tiny priors (+ realistic UNets on CUDA)
    PYTHONPATH=src .venv/bin/python benchmarks/priors.py --realistic sd --device cpu

A step is what a stage pays per iteration: guidance call (VAE encode with gradient, UNet
forward(s) without gradient, surrogate loss) plus ``loss.backward()`` into the frames.
Tiny priors are the ``cpu-tiny`` preset's (random weights, tiny resolutions). The
realistic rows build random-weight UNets of the published sizes (SD 2.1 base /
MVDream: 865 M parameters, 64×64 latents; ZeroScope: UNet3D, 16 frames of 40×72 latents)
and time one classifier-free-guided UNet forward (batch 2), fp16 on CUDA, fp32 on CPU.
Peak memory: CUDA max_memory_allocated per row; on CPU the process's peak RSS so far.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time

import torch

from textmesh4d.guidance.base import GuidanceInput
from textmesh4d.guidance.presets import get_preset
from textmesh4d.guidance.registry import build_guidance
from textmesh4d.render.camera import Cameras

SD21_UNET = dict(
    sample_size=64,
    cross_attention_dim=1024,
    attention_head_dim=(5, 10, 20, 20),
    use_linear_projection=True,
    block_out_channels=(320, 640, 1280, 1280),
)
ZEROSCOPE_UNET = dict(
    sample_size=32,
    cross_attention_dim=1024,
    attention_head_dim=64,
    block_out_channels=(320, 640, 1280, 1280),
)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def _peak_mib(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _time(fn, args: tuple, device: torch.device, repeats: int) -> tuple[float, float]:
    """(median, min) seconds of ``fn(*args)`` after one warm-up call."""
    fn(*args)  # warm-up (kernel selection, lazy init)
    _sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn(*args)
        _sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times), min(times)


def _guidance_step(guidance, frames: torch.Tensor, cameras: Cameras) -> None:
    out = guidance(GuidanceInput(frames, cameras, step=10, max_steps=100))
    out.loss.backward()


@torch.no_grad()
def _unet_forward(unet, x: torch.Tensor, t: torch.Tensor, context: torch.Tensor) -> None:
    unet(x, t, encoder_hidden_states=context)


def tiny_rows(device: torch.device, repeats: int) -> list[dict]:
    preset = get_preset("cpu-tiny")
    cases = [
        ("sds (tiny)", preset.sds, 1, 1),
        ("mvdream (tiny)", preset.mvdream, 4, 1),
        ("vsd (tiny)", preset.vsd, 1, 1),
        ("video (tiny)", preset.video, 1, 8),
    ]
    rows = []
    for name, config, batch, length in cases:
        _reset_peak(device)
        guidance = build_guidance(config, "a corgi running", device=device)
        cameras = Cameras.orbit(
            torch.full((batch,), 15.0), torch.linspace(-180, 90, batch), 2.0
        ).to(device)
        frames = torch.rand(batch, length, 32, 32, 3, device=device, requires_grad=True)
        median, best = _time(_guidance_step, (guidance, frames, cameras), device, repeats)
        rows.append(
            {
                "prior": name,
                "input": f"{batch}×{length}×32×32",
                "median_ms": 1e3 * median,
                "min_ms": 1e3 * best,
                "peak_mib": _peak_mib(device),
            }
        )
    return rows


def realistic_rows(device: torch.device, which: str, repeats: int) -> list[dict]:
    from diffusers import UNet2DConditionModel, UNet3DConditionModel

    dtype = torch.float16 if device.type == "cuda" else torch.float32
    rows = []
    cases = []
    if which in ("sd", "all"):
        cases.append(
            ("SD 2.1 / MVDream UNet (random)", UNet2DConditionModel, SD21_UNET, (2, 4, 64, 64))
        )
    if which in ("video", "all"):
        cases.append(
            ("ZeroScope UNet3D (random)", UNet3DConditionModel, ZEROSCOPE_UNET, (2, 4, 16, 40, 72))
        )
    for name, cls, config, shape in cases:
        _reset_peak(device)
        with torch.device(device):
            unet = cls(**config).to(dtype).eval().requires_grad_(False)
        x = torch.randn(shape, device=device, dtype=dtype)
        t = torch.tensor([500, 500], device=device)
        context = torch.randn(2, 77, 1024, device=device, dtype=dtype)
        median, best = _time(_unet_forward, (unet, x, t, context), device, repeats)
        params = sum(p.numel() for p in unet.parameters()) / 1e6
        rows.append(
            {
                "prior": name,
                "input": "×".join(map(str, shape)) + f" {str(dtype)[6:]}, {params:.0f}M params",
                "median_ms": 1e3 * median,
                "min_ms": 1e3 * best,
                "peak_mib": _peak_mib(device),
            }
        )
        del unet
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument(
        "--realistic",
        choices=("none", "sd", "video", "all"),
        default=None,
        help="default: all on CUDA, none on CPU",
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--json", action="store_true", help="print JSON instead of a Markdown table"
    )
    args = parser.parse_args()
    device = torch.device(args.device)
    realistic = args.realistic or ("all" if device.type == "cuda" else "none")
    rows = tiny_rows(device, args.repeats)
    if realistic != "none":
        rows += realistic_rows(device, realistic, args.repeats)
    name = (
        torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"CPU, {torch.get_num_threads()} threads"
    )
    if args.json:
        print(json.dumps({"device": name, "torch": torch.__version__, "rows": rows}, indent=2))
        return
    print(f"device: {name}, torch {torch.__version__}\n")
    print("| prior | input | median ms | min ms | peak MiB |")
    print("|---|---|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['prior']} | {r['input']} | {r['median_ms']:.1f} | {r['min_ms']:.1f} | {r['peak_mib']:.0f} |"
        )


if __name__ == "__main__":
    main()
