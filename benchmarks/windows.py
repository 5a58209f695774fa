"""Benchmark of windows and loops in the dynamic stage: step cost against L, fit quality against W.

**Cost.** One dynamic step (the method's Jacobian deformation, reference guidance, the
same mesh and views) at L = 12, 48 and 120 frames with a window of W = 12: the median
wall time of ``--repeat`` steps after a warm-up that gives every frame its Adam state,
the three lengths alternated step by step in one process (a shared machine's load hits
them alike); the step's peak memory: on the
CPU the peak bytes of the tensors allocated during one step (torch's memory profiler,
in a separate, untimed step), on CUDA the peak allocated over the step; and the state
that grows with L (per-frame parameters and their Adam moments).

**Quality.** A known looping motion of ``--frames`` (48) frames, the ground truth of a
built-in scene other than the demo's flag (``--scenes``, default ``tube``, a bend to one
side and back, and ``flapping``, two wings beating; phase i/L), fitted from its reference views by
{W = L; W = 12 with ``loop``; W = 12 without} at equal compute: the windowed fits get L/W
times the steps. Reported: the Chamfer distance to the ground truth over all L frames
(squared, as in metrics.json; ``rest``: the unmoved mesh's), and the wrap step's displacement (frame L−1 → 0, mean over
vertices) over the ground truth's.

    python benchmarks/windows.py                         # both parts, a few minutes
    python benchmarks/windows.py --part cost --full      # and the unwindowed W = L steps
    python benchmarks/windows.py --part quality --scenes tube flapping --steps 80
    python benchmarks/windows.py --threads 2 --json windows.json
    python benchmarks/windows.py --part quality --seeds 0 1 2 3 4 5 6 7 8 9   # seed spread

With ``--seeds`` the quality fits run once per seed (each seed draws its own cameras,
windows and samples) and a last table gives, per scene and variant, the median, smallest
and largest of the wrap ratio and of the Chamfer ratio over the seeds: one seed's wrap
step is one pair of frames, so its ratio moves by tenths from seed to seed.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch


def _step_peak_bytes(stage, step: int) -> int:
    """Peak bytes of the CPU tensors a step allocates (torch's memory profiler timeline)."""
    from torch.profiler import ProfilerActivity, profile
    from torch.profiler._memory_profiler import Action

    with profile(
        activities=[ProfilerActivity.CPU], profile_memory=True, record_shapes=True, with_stack=True
    ) as prof:
        stage.step(step)
    current = peak = 0
    for _, action, (key, _version), size in prof._memory_profile().timeline:
        if key.device.type != "cpu":
            continue
        if action == Action.CREATE:
            current += size
        elif action == Action.DESTROY:
            current -= size
        peak = max(peak, current)
    return peak


def _stage(
    scene_name: str, length: int, window: int, loop: bool, steps: int, args, device,
    starts: str = "random",
):  # fmt: skip
    from textmesh4d.dynamic.scenes import load_scene
    from textmesh4d.dynamic.stage import DynamicStage, DynamicStageConfig
    from textmesh4d.guidance.reference import ReferenceGuidance

    scene = load_scene(scene_name, length)
    mesh = scene.mesh.to(device)
    guidance = ReferenceGuidance.from_sequence(
        scene.gt_frames.to(device), mesh.faces, scene.cameras(args.reference_resolution).to(device),
        uvs=mesh.uvs, uv_faces=mesh.uv_faces, texture=mesh.texture,
    )  # fmt: skip
    cfg = DynamicStageConfig(
        num_frames=length, window=window, loop=loop, steps=steps,
        resolution=args.resolution, views_per_step=args.views, seed=args.seed,
        window_starts=starts,
    )  # fmt: skip
    return scene, DynamicStage(mesh, guidance, cfg)


def cost(args, device) -> list[dict]:
    # every L with W = --window, and (--full) with W = L: the unwindowed stage's step
    keys = [(n, args.window) for n in args.lengths]
    if args.full:
        keys += [(n, n) for n in args.lengths if n != args.window]
    # stride windows: after the warm-up every frame has its Adam moments (allocated on a
    # frame's first window), so the timed and profiled steps are steady-state ones
    stages = {
        (n, w): _stage(args.cost_scene, n, w, False, 10**6, args, device, "stride")[1]
        for n, w in keys
    }
    times: dict = {k: [] for k in keys}
    peaks: dict = {k: [] for k in keys}
    warm = {k: stages[k].sampler.coverage_bound() + 1 for k in keys}
    for k in keys:  # warm-up: caches, first allocations, every frame's Adam state
        for step in range(warm[k]):
            stages[k].step(step)
    cuda = device.type == "cuda"
    for rep in range(1, args.repeat + 1):
        for k in keys:
            if cuda:
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
                base = torch.cuda.memory_allocated()
            start = time.perf_counter()
            stages[k].step(warm[k] + rep)
            if cuda:
                torch.cuda.synchronize()
                peaks[k].append(torch.cuda.max_memory_allocated() - base)
            times[k].append(time.perf_counter() - start)
    if not cuda:  # one profiled step each (the profiler slows it: not timed)
        for k in keys:
            peaks[k].append(_step_peak_bytes(stages[k], warm[k] + args.repeat + 1))
    rows = []
    for k in keys:
        peak = max(peaks[k]) if peaks[k] else None
        # what grows with L: the per-frame parameters and their two Adam moments
        state = 3 * sum(p.numel() * p.element_size() for p in stages[k].parameters)
        rows.append({
            "L": k[0], "W": k[1], "seconds": statistics.median(times[k]),
            "peak_bytes": peak, "state_bytes": state,
        })  # fmt: skip
    first = rows[0]
    for row in rows:
        row["time_ratio"] = row["seconds"] / first["seconds"]
        row["memory_ratio"] = (
            row["peak_bytes"] / first["peak_bytes"]
            if row["peak_bytes"] and first["peak_bytes"]
            else None
        )
    return rows


def quality(args, device) -> list[dict]:
    from textmesh4d.geometry.metrics import MetricsConfig, loop_closure, sequence_metrics

    length, window = args.frames, args.window
    variants = [("W=L", 0, False, args.steps)]
    variants += [(f"W={window} loop", window, True, args.steps * length // window)]
    variants += [(f"W={window}", window, False, args.steps * length // window)]
    metrics_cfg = MetricsConfig(num_samples=args.metric_samples, self_intersections=False)
    rows = []
    for scene_name in args.scenes:
        for name, w, loop, steps in variants:
            scene, stage = _stage(scene_name, length, w, loop, steps, args, device)
            start = time.perf_counter()
            frames = stage.run(progress=False).frames.cpu()
            seconds = time.perf_counter() - start
            mesh, gt = scene.mesh, scene.gt_frames
            geo = sequence_metrics(frames, mesh.vertices, mesh.faces, gt, config=metrics_cfg)
            fit, truth = loop_closure(frames), loop_closure(gt)
            rows.append({
                "scene": scene_name, "variant": name, "L": length, "W": stage.window_size,
                "loop": loop, "steps": steps, "seconds": seconds,
                "chamfer_mean": geo["chamfer_mean"], "vertex_error_mean": geo["vertex_error_mean"],
                "wrap_displacement": fit["wrap_displacement"],
                "gt_wrap_displacement": truth["wrap_displacement"],
                "wrap_over_gt": fit["wrap_displacement"] / truth["wrap_displacement"],
                "displacement_ratio": fit["displacement_ratio"],
                "gt_displacement_ratio": truth["displacement_ratio"],
            })  # fmt: skip
        rest = scene.mesh.vertices.expand(length, -1, -1)
        still = sequence_metrics(
            rest, rest[0], scene.mesh.faces, scene.gt_frames, config=metrics_cfg
        )
        base = next(r for r in rows if r["scene"] == scene_name and r["variant"] == "W=L")
        for r in rows:
            if r["scene"] == scene_name:
                r["chamfer_over_full"] = r["chamfer_mean"] / base["chamfer_mean"]
                r["rest_chamfer_mean"] = still["chamfer_mean"]
    return rows


def spread(rows: list[dict]) -> list[dict]:
    """Per (scene, variant) of the quality rows: median, min and max of the two ratios."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["scene"], r["variant"]), []).append(r)
    out = []
    for (scene, variant), group in groups.items():
        entry = {"scene": scene, "variant": variant, "seeds": [r["seed"] for r in group]}
        for key in ("wrap_over_gt", "chamfer_over_full"):
            values = [r[key] for r in group]
            entry[key] = {
                "median": statistics.median(values),
                "min": min(values),
                "max": max(values),
            }
        out.append(entry)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--part", choices=("cost", "quality", "both"), default="both")
    parser.add_argument("--lengths", type=int, nargs="+", default=[12, 48, 120])
    parser.add_argument("--window", type=int, default=12)
    parser.add_argument("--repeat", type=int, default=15, help="timed steps per length")
    parser.add_argument("--full", action="store_true", help="also time W = L at every L")
    parser.add_argument("--cost-scene", default="tube")
    parser.add_argument("--scenes", nargs="+", default=["tube", "flapping"])
    parser.add_argument("--frames", type=int, default=48, help="L of the quality fits")
    parser.add_argument("--steps", type=int, default=60, help="steps of the W = L fit")
    parser.add_argument("--resolution", type=int, default=32, help="training render size")
    parser.add_argument("--reference-resolution", type=int, default=48)
    parser.add_argument("--views", type=int, default=2, help="views per step")
    parser.add_argument("--metric-samples", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--seeds", type=int, nargs="+", help="quality fits once per seed, then their spread"
    )
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    info = {
        "command": "python benchmarks/windows.py " + " ".join(__import__("sys").argv[1:]),
        "machine": platform.processor() or platform.machine(),
        "threads": torch.get_num_threads(),
        "device": str(device),
    }
    if args.part in ("cost", "both"):
        rows = cost(args, device)
        info["cost"] = rows
        print(
            f"step cost, W={args.window}, {args.views} views at {args.resolution}px ({args.cost_scene})"
        )
        print(
            f"{'L':>5} {'W':>4} {'ms/step':>9} {'x L0':>6} {'peak MiB':>9} {'x L0':>6} "
            f"{'state MiB':>10}"
        )
        for r in rows:
            mib = "n/a" if r["peak_bytes"] is None else f"{r['peak_bytes'] / 2**20:.1f}"
            mem = "n/a" if r["memory_ratio"] is None else f"{r['memory_ratio']:.2f}"
            print(
                f"{r['L']:>5} {r['W']:>4} {1000 * r['seconds']:>9.1f} {r['time_ratio']:>6.2f} {mib:>9} {mem:>6} "
                f"{r['state_bytes'] / 2**20:>10.2f}"
            )
    if args.part in ("quality", "both"):
        info["quality"] = []
        for seed in args.seeds or [args.seed]:
            args.seed = seed
            rows = [{**r, "seed": seed} for r in quality(args, device)]
            info["quality"] += rows
            print(
                f"fit quality, L={args.frames}, equal compute ({args.steps} steps at W=L), "
                f"seed {seed}"
            )
            print(
                f"{'scene':>9} {'variant':>10} {'steps':>6} {'Chamfer':>10} {'x W=L':>6} "
                f"{'rest':>9} {'wrap/GT':>8} {'s':>6}"
            )
            for r in rows:
                print(
                    f"{r['scene']:>9} {r['variant']:>10} {r['steps']:>6} "
                    f"{r['chamfer_mean']:>10.3g} {r['chamfer_over_full']:>6.2f} "
                    f"{r['rest_chamfer_mean']:>9.3g} {r['wrap_over_gt']:>8.2f} {r['seconds']:>6.0f}"
                )
        if args.seeds and len(args.seeds) > 1:
            info["quality_spread"] = spread(info["quality"])
            print(f"over {len(args.seeds)} seeds: median [smallest, largest]")
            print(f"{'scene':>9} {'variant':>10} {'wrap/GT':>20} {'Chamfer x W=L':>20}")
            for r in info["quality_spread"]:
                w, c = r["wrap_over_gt"], r["chamfer_over_full"]
                print(
                    f"{r['scene']:>9} {r['variant']:>10} "
                    f"{w['median']:>6.2f} [{w['min']:.2f}, {w['max']:.2f}]   "
                    f"{c['median']:>6.2f} [{c['min']:.2f}, {c['max']:.2f}]"
                )
    if args.json:
        args.json.write_text(json.dumps(info, indent=2) + "\n")


if __name__ == "__main__":
    main()
