"""The priors' levers on the CPU: step time, peak activations and FLOPs of one SD SDS call.

    PYTHONPATH=src python benchmarks/levers.py --resolution 64 --views 4 --rounds 5

A tiny Stable Diffusion prior (cpu-tiny's architecture: random weights, fp32) scores
``--views`` renders at ``--resolution``² and back-propagates to them, with each lever in turn;
the variants alternate within every round (so a shared machine's load hits all alike) and
the table gives the median step time over the rounds, the peak bytes of tensors alive at once
during the call (textmesh4d.flops.LiveBytes: activations and temporaries, no allocator slack;
a separate untimed call after a warm-up) and the FLOPs counted (FlopCounterMode) with the encoder calls.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

VARIANTS = {
    "plain (no checkpoint)": ({"chunk_size": 1}, {}, "same"),
    "checkpoint": ({"chunk_size": 1, "checkpoint": True}, {}, "same"),
    "checkpoint_auto (fits: kept)": (
        {"chunk_size": 1, "checkpoint": True, "checkpoint_auto": True}, {}, "same"
    ),
    "frames_with_grad = 1": ({"chunk_size": 1, "frames_with_grad": 1}, {}, "changes"),
    "views_per_step = 2": ({"chunk_size": 1}, {"views_per_step": 2}, "changes"),
}  # fmt: skip


def build(vae: dict, sds: dict, resolution: int):
    from textmesh4d.guidance.registry import build_guidance
    from textmesh4d.guidance.score_distillation import Precision, VaeEncodeConfig, WeightSource
    from textmesh4d.guidance.sds import SDSConfig

    config = SDSConfig(
        weights=WeightSource.TINY_RANDOM,
        precision=Precision.FP32,
        resolution=resolution,
        vae=VaeEncodeConfig(**vae),
        **sds,
    )
    return build_guidance(config, "a corgi")


def call(guidance, views: int, resolution: int):
    import torch

    from textmesh4d.guidance.base import GuidanceInput
    from textmesh4d.render.camera import Cameras

    frames = torch.rand(
        views, 1, resolution, resolution, 3, generator=torch.Generator().manual_seed(0)
    )
    frames.requires_grad_()
    az = torch.linspace(0, 270, views)
    out = guidance(GuidanceInput(frames, Cameras.orbit(torch.zeros(views), az), 5, 10))
    out.loss.backward()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    import torch

    from textmesh4d.flops import LiveBytes, count_flops

    torch.set_num_threads(args.threads)
    priors = {k: build(v, s, args.resolution) for k, (v, s, _) in VARIANTS.items()}
    figures = {}
    for name, g in priors.items():
        call(g, args.views, args.resolution)  # warm-up: checkpoint_auto's one-off meta count
        memory = LiveBytes()
        with memory:
            flops, _ = count_flops(call, g, args.views, args.resolution)
        figures[name] = {"flops": flops, "peak": memory.peak}
    times = {k: [] for k in priors}
    for _ in range(args.rounds):
        for name, g in priors.items():
            start = time.process_time()
            call(g, args.views, args.resolution)
            times[name].append(time.process_time() - start)
    print(
        f"tiny SD SDS, {args.views} views at {args.resolution}², {args.threads} thread(s), "
        f"CPU time, median of {args.rounds} alternating rounds\n"
    )
    print("| lever | result | step ms | peak live MiB | MFLOP |")
    print("|---|---|---:|---:|---:|")
    for name, (_, _, effect) in VARIANTS.items():
        f = figures[name]
        print(
            f"| {name} | {effect} | {statistics.median(times[name]) * 1e3:.1f} "
            f"| {f['peak'] / 2**20:.1f} | {f['flops'] / 1e6:.1f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
