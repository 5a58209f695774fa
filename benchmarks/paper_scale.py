"""Paper scale: time and peak memory of one step of each phase of a ``paper`` run.

    PYTHONPATH=src python benchmarks/paper_scale.py --device cpu --steps 1 --json out.json
    PYTHONPATH=src python benchmarks/paper_scale.py --device cuda --steps 3
    PYTHONPATH=src python benchmarks/paper_scale.py --preset paper-lowvram --phases dynamic
    PYTHONPATH=src python benchmarks/paper_scale.py --preset cpu-tiny --steps 2   # seconds
    PYTHONPATH=src python benchmarks/paper_scale.py --flops --preset paper --json flops.json
    PYTHONPATH=src python benchmarks/paper_scale.py --utilization timings.json   # after a timing run

``--flops`` runs nothing: it counts (textmesh4d.flops, the meta device) the FLOPs of one step
of each phase by component, the weights' bytes and the peak activations, the whole run's
total, and the floor on each GPU (the total at the card's dense fp16/bf16 tensor peak, and at
40 % of it). Counted components are marked ``counted``, formulas ``analytic``.

Runs K steps of each phase of the preset (default ``paper-rehearsal``: ``paper``'s models,
resolutions, views, frames and scales with full-size random weights, nothing
downloaded), each phase in its own process so that peak memory is per phase:

- ``neus``: a NeuS step of the static stage, MVDream (4 views) + Stable Diffusion SDS;
- ``refine``: a Jacobian refinement step of the mesh marching cubes extracts from the
  initial SDF (a sphere), with both static priors;
- ``dynamic``: a dynamic step with video SDS on an icosphere of about marching cubes'
  target face count, textured at the static stage's texture resolution.

Any other preset runs with its own weights, except that ``paper`` and ``paper-lowvram``
are switched to ``random`` weights here (so nothing is downloaded; the sizes are the same).
Each row: ``phase, device, dtype, step_seconds`` (median of the K timed steps),
``peak_memory_mib`` (CUDA: ``torch.cuda.max_memory_allocated``; CPU: the phase process's
peak resident set from ``getrusage``; both over the whole process, set-up included),
``steps_in_preset`` (the ``paper`` preset's steps of that phase), ``projected_seconds``
(their product), ``shapes`` (what each prior saw: rendered frames, VAE encoder input,
UNet input, whose first dimension is the batch with classifier-free guidance), and
``setup_seconds`` / ``warmup_seconds`` (building the priors and the stage, and untimed
steps), which are not part of ``step_seconds``. The projected total of a full run is
the phases' projected seconds plus the set-up of the ``neus`` and ``dynamic`` phases
(the static and the video priors are each built once per run).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PHASES = ("neus", "refine", "dynamic")
"""The phases, in the order of a run."""
PROMPT = "a panda dancing"
"""The prompt every phase is conditioned on."""
PAPER_HOURS = 1.5
"""The paper's reported time of one run on an RTX A5000 (24 GB)."""


# --------------------------------------------------------------------------- the phase process
class _Recorder:
    """A guidance seen through: notes the shape of the frames of each call, delegates the rest."""

    def __init__(self, guidance, shapes: dict) -> None:
        self._guidance, self._shapes = guidance, shapes

    def __call__(self, inputs):
        self._shapes["frames"] = list(inputs.frames.shape)
        return self._guidance(inputs)

    def __getattr__(self, name):
        return getattr(self._guidance, name)


def _first_tensor(args: tuple, kwargs: dict):
    import torch

    for value in (*args, *kwargs.values()):
        if isinstance(value, torch.Tensor):
            return value
    return None


def _watch(guidance, name: str, shapes: dict) -> _Recorder:
    """Record the frames, VAE encoder input and UNet input shapes of ``guidance`` in ``shapes[name]``."""
    seen = shapes.setdefault(name, {})
    parts = guidance.components

    def hook(key: str):
        def record(module, args, kwargs):
            x = _first_tensor(args, kwargs)
            if x is not None:
                seen[key] = list(x.shape)
                seen[f"{key}_calls"] = seen.get(f"{key}_calls", 0) + 1

        return record

    parts.unet.register_forward_pre_hook(hook("unet_input"), with_kwargs=True)
    parts.vae.encoder.register_forward_pre_hook(hook("vae_encoder_input"), with_kwargs=True)
    seen["dtype"] = str(next(parts.unet.parameters()).dtype).removeprefix("torch.")
    seen["source"] = parts.source
    return _Recorder(guidance, seen)


def _config(preset: str, device: str, overrides: list[str]):
    from textmesh4d.guidance.score_distillation import WeightSource
    from textmesh4d.pipeline import resolve_config

    cfg = resolve_config(preset, prompt=PROMPT, overrides=[f"device={device}", *overrides])
    p = cfg.priors
    for prior in (p.mvdream, p.sds, p.vsd, p.video):
        if prior.loading.weights is WeightSource.PRETRAINED:
            prior.loading.weights = WeightSource.RANDOM
    return cfg


def _textured_sphere(target_faces: int, texture_size: int, device):
    """An icosphere with at least ``target_faces`` faces (and under 4×), spherical UVs and a
    random texture of ``texture_size``²."""
    import torch

    from textmesh4d.geometry.mesh import Mesh
    from textmesh4d.geometry.primitives import icosphere

    level = max(0, math.ceil(math.log(max(target_faces, 20) / 20, 4)))
    v, f = icosphere(level, 0.5)
    u = 0.5 + torch.atan2(v[:, 0], v[:, 2]) / (2 * math.pi)
    w = 0.5 + torch.asin((v[:, 1] / 0.5).clamp(-1, 1)) / math.pi
    texture = torch.rand(texture_size, texture_size, 3, generator=torch.Generator().manual_seed(0))
    mesh = Mesh(v, f, uvs=torch.stack([u, w], -1), uv_faces=f.clone(), texture=texture)
    return mesh.to(device)


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_phase(
    phase: str, preset: str, device_name: str, steps: int, warmup: int, overrides: list[str]
) -> dict:
    """Build ``phase`` of ``preset`` on ``device_name``, run ``warmup`` + ``steps`` steps; one row.

    An allocation failure (out of memory, or over ``--memory-limit-gib``) ends the phase
    with a row holding ``error``, the peak memory so far and the time spent."""
    import torch

    start = time.perf_counter()
    cfg = _config(preset, device_name, overrides)
    device = torch.device(device_name)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    row: dict = {"phase": phase, "preset": preset, "overrides": overrides}
    try:
        _build_and_step(row, phase, cfg, device, steps, warmup, start)
    except (MemoryError, RuntimeError) as exc:  # out of memory: the phase's figures so far
        row["error"] = _error_text(exc)
        row.setdefault("setup_seconds", time.perf_counter() - start)
        row["seconds_until_error"] = time.perf_counter() - start
    row.update(_peak_and_device(device))
    return row


def _error_text(exc: BaseException) -> str:
    """One line for a failed phase: the allocation that failed, or the exception's first line."""
    text = str(exc).strip()
    wanted = re.search(r"tried to allocate (\d+) bytes", text)
    if wanted:
        return f"out of memory (an allocation of {int(wanted.group(1)) / 2**30:.2f} GiB failed)"
    wanted = re.search(r"Tried to allocate ([\d.]+ [GMK]iB)", text)  # CUDA
    if wanted:
        return f"out of CUDA memory (an allocation of {wanted.group(1)} failed)"
    first = text.splitlines()[0] if text else ""
    return f"{type(exc).__name__}: {first[:200]}"


def _count_neus_samples(neus, shapes: dict) -> None:
    """Count the volume samples NeuS evaluates per step: summed over the chunks of a chunked
    render, a checkpointed chunk's recomputation in the backward counted again (``samples_calls``
    tells the evaluations apart); counted before each evaluation, so a step that runs out of
    memory still reports them."""
    evaluate = neus.sdf_and_gradient
    seen = shapes.setdefault("neus", {"samples": 0, "samples_calls": 0})

    def counted(x, *args, **kwargs):
        seen["samples"] += int(x.shape[0])
        seen["samples_calls"] += 1
        return evaluate(x, *args, **kwargs)

    neus.sdf_and_gradient = counted


def _peak_and_device(device) -> dict:
    import torch

    from textmesh4d.doctor import cpu_name

    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device) / 2**20
        label = torch.cuda.get_device_name(device)
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
        label = f"{cpu_name()}, {torch.get_num_threads()} threads"
    return {"peak_memory_mib": peak, "device": label}


def _build_and_step(row: dict, phase: str, cfg, device, steps: int, warmup: int, start: float):
    import torch
    from tqdm.auto import tqdm

    from textmesh4d.dynamic.stage import DynamicStage
    from textmesh4d.guidance.registry import build_guidance
    from textmesh4d.static.stage import StaticStage

    torch.manual_seed(cfg.seed)
    p = cfg.priors
    shapes: dict = {}
    row["shapes"] = shapes
    if phase in ("neus", "refine"):
        g3d = _watch(build_guidance(p.mvdream, cfg.prompt, device=device), "mvdream", shapes)
        g2d = _watch(
            build_guidance(p.static_2d_config, cfg.prompt, device=device), p.static_2d, shapes
        )
        stage = StaticStage(cfg.static, g3d, g2d, device=device, seed=cfg.seed, progress=False)
        if phase == "neus":
            _count_neus_samples(stage.neus, shapes)
        if phase == "refine":
            stage.extract()
            stage.phase = "refine"
            shapes["mesh"] = {"faces": len(stage.refiner.faces)}
        step_fn = _static_steps(stage, stage.refine_step if phase == "refine" else stage.neus_step)
        dtype = shapes["mvdream"]["dtype"]
    else:
        video = _watch(build_guidance(p.video, cfg.prompt, device=device), "video", shapes)
        s = cfg.static
        mesh = _textured_sphere(s.marching_cubes.target_faces, s.texture.resolution, device)
        shapes["mesh"] = {"faces": len(mesh.faces), "texture": s.texture.resolution}
        stage = DynamicStage(mesh, video, cfg.dynamic)
        step_fn = _dynamic_steps(stage)
        dtype = shapes["video"]["dtype"]
    _sync(device)
    row["dtype"] = dtype
    row["setup_seconds"] = time.perf_counter() - start

    times: list[float] = []
    warm_start = time.perf_counter()
    for _ in range(warmup):
        step_fn()
    _sync(device)
    row["warmup_seconds"], row["warmup_steps"] = time.perf_counter() - warm_start, warmup
    for _ in tqdm(range(steps), desc=f"{phase} steps", leave=False):
        t0 = time.perf_counter()
        step_fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
        row["step_times"] = times
    row["step_seconds"] = statistics.median(times)
    for seen in shapes.values():  # counts per step
        for key in [k for k in seen if k.endswith("_calls") or k == "samples"]:
            seen[key] = seen[key] / (warmup + steps)


def _static_steps(stage, step):
    """The static stage's ``step()`` (neus or refine) as a call that also counts the stage's step."""

    def call():
        out = step()
        stage.step += 1
        return out

    return call


def _dynamic_steps(stage):
    """The dynamic stage's ``step(i)`` as a no-argument call counting i up."""
    count = [0]

    def call():
        out = stage.step(count[0])
        count[0] += 1
        return out

    return call


# --------------------------------------------------------------------------- --flops
def flops_report(preset: str, json_path: Path | None) -> int:
    """Print the per-phase FLOP table of ``preset``, the run's total and the floor per GPU."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from textmesh4d.flops import GPUS, PLAUSIBLE_UTILIZATION, floor_seconds, gpu_peak
    from textmesh4d.flops_phases import phase_counts, phase_dict, run_flops

    cfg = _config(preset, "cpu", [])
    phases = phase_counts(cfg)
    total = run_flops(phases)
    print(f"FLOPs of a `{preset}` run, counted (meta device; priors' weights in fp16)\n")
    print("| phase | component | TFLOP per step | how |")
    print("|---|---|---:|---|")
    for ph in phases:
        for c in ph.components:
            print(f"| {ph.phase} | {c.name} | {c.flops / 1e12:.4g} | {c.method.value} |")
    print("\n| phase | steps | TFLOP per step | PFLOP in the run | weights | peak activations |")
    print("|---|---:|---:|---:|---:|---:|")
    for ph in phases:
        print(
            f"| {ph.phase} | {ph.steps} | {ph.step_flops / 1e12:.2f} | {ph.total_flops / 1e15:.1f} "
            f"| {ph.weight_bytes / 2**30:.2f} GiB | {ph.activation_bytes / 2**30:.2f} GiB |"
        )
    print(f"\nwhole run: {total / 1e15:.1f} PFLOP ({total:.3g} FLOPs)\n")
    pct = round(PLAUSIBLE_UTILIZATION * 100)
    print(f"| GPU | dense fp16/bf16 TFLOP/s | floor at peak | at {pct} % | source |")
    print("|---|---:|---:|---:|---|")
    floors = []
    for gpu in GPUS:
        full, plausible = (
            floor_seconds(total, gpu),
            floor_seconds(total, gpu, PLAUSIBLE_UTILIZATION),
        )
        floors.append(
            {
                "gpu": gpu.name,
                "tflops": gpu.tflops,
                "source": gpu.source,
                "floor_seconds": full,
                "floor_seconds_at_40pct": plausible,
            }
        )
        print(
            f"| {gpu.name} | {gpu.tflops:,.1f} | {_fmt_time(full)} | {_fmt_time(plausible)} | {gpu.source} |"
        )
    levers = _lever_rows(cfg, total)
    # the share of the card's peak at which the count takes the paper's time
    needed = floor_seconds(total, gpu_peak("RTX A5000")) / (PAPER_HOURS * 3600)
    print(
        f"\nthe paper's {PAPER_HOURS} h on an RTX A5000 would need {needed:.0%} of its dense "
        "tensor peak for this count"
    )
    if json_path:
        from textmesh4d.fileio import write_json

        write_json(
            json_path,
            {
                "command": " ".join([Path(sys.executable).name, *sys.argv]),
                "preset": preset,
                "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                "phases": [phase_dict(ph) for ph in phases],
                "total_flops": total,
                "floors": floors,
                "paper_hours": PAPER_HOURS,
                "a5000_utilization_for_paper_hours": needed,
                "levers": levers,
            },
        )
    return 0


def _lever_rows(cfg, base_total: float) -> list[dict]:
    """The run's FLOPs with each lever of the priors, printed as a table; the rows."""
    import copy

    from textmesh4d.flops import floor_seconds, gpu_peak
    from textmesh4d.flops_phases import phase_counts, run_flops

    def variant(fn):
        c = copy.deepcopy(cfg)
        fn(c)
        return c

    def frames4(c):
        c.priors.video.vae.frames_with_grad = 4

    def views2(c):
        c.priors.sds.views_per_step = 2

    def both(c):
        frames4(c)
        views2(c)

    cases = [
        ("as configured: every encode with gradient checkpointed", cfg, False, "same"),
        ("`checkpoint_auto` where the activations fit (an 80 GB card)", cfg, True, "same"),
        ("... and 4 of 24 video frames with gradient", variant(frames4), True, "changes"),
        ("... and SD on 2 of 4 views a step", variant(views2), True, "changes"),
        ("... both", variant(both), True, "changes"),
    ]
    h100 = gpu_peak("H100")
    print("\n| lever | result | PFLOP in the run | × as configured | H100 floor |")
    print("|---|---|---:|---:|---:|")
    rows = []
    for name, c, fit, effect in cases:
        total = run_flops(phase_counts(c, activations_fit=fit))
        floor = floor_seconds(total, h100)
        print(
            f"| {name} | {effect} | {total / 1e15:.1f} | {total / base_total:.2f} | {_fmt_time(floor)} |"
        )
        rows.append({"lever": name, "result": effect, "total_flops": total})
    print("(bf16 instead of fp16, SDPA, torch.compile: the same FLOPs, a higher utilization)")
    return rows


# --------------------------------------------------------------------------- --utilization
MEASURED_TO_COUNTED = {"neus": "neus-low", "refine": "refine", "dynamic": "dynamic"}
"""The counted phase a measured row stands for (a measured neus step is step 0: low resolution)."""


def utilization_report(measured: Path, json_path: Path | None) -> int:
    """Counted FLOPs ÷ measured step time ÷ the card's peak, per phase of a --json of timings."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from textmesh4d.doctor import detect_device
    from textmesh4d.flops import gpu_peak
    from textmesh4d.flops_phases import phase_counts

    data = json.loads(measured.read_text())
    cfg = _config(data["preset"], "cpu", data.get("overrides", []))
    # useful work: encodes counted without the checkpoint's recomputation
    counts = {p.phase: p for p in phase_counts(cfg, activations_fit=True)}
    print("| phase | device | step | counted TFLOP | achieved TFLOP/s | peak | utilization |")
    print("|---|---|---:|---:|---:|---:|---:|")
    rows = []
    for r in data["rows"]:
        if "error" in r or r["phase"] not in MEASURED_TO_COUNTED:
            print(f"| {r['phase']} | {r.get('device', '')} | failed | | | | |")
            continue
        gpu = gpu_peak(r["device"])
        peak = gpu.tflops if gpu else detect_device("cpu").tflops  # CPU rows: the estimate
        flops = counts[MEASURED_TO_COUNTED[r["phase"]]].step_flops
        achieved = flops / r["step_seconds"] / 1e12
        rows.append(
            {
                "phase": r["phase"],
                "device": r["device"],
                "step_seconds": r["step_seconds"],
                "counted_flops": flops,
                "achieved_tflops": achieved,
                "peak_tflops": peak,
                "utilization": achieved / peak,
            }
        )
        print(
            f"| {r['phase']} | {r['device']} | {_fmt_time(r['step_seconds'])} | {flops / 1e12:.3g} "
            f"| {achieved:.3g} | {peak:.4g}{'' if gpu else ' (CPU estimate)'} | {achieved / peak:.1%} |"
        )
    if json_path:
        from textmesh4d.fileio import write_json

        write_json(json_path, {"measured": str(measured), "preset": data["preset"], "rows": rows})
    return 0 if rows else 1


# --------------------------------------------------------------------------- the driver
def paper_steps() -> dict[str, int]:
    """Steps of each phase in a full ``paper`` run."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from textmesh4d.pipeline import resolve_config

    cfg = resolve_config("paper", prompt=PROMPT)
    return {
        "neus": cfg.static.optim.steps,
        "refine": cfg.static.refine.steps,
        "dynamic": cfg.dynamic.steps,
    }


def _run_worker(args, phase: str) -> dict:
    """``phase`` in a fresh process; its row, or a row with ``error`` when it failed."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "row.json"
        cmd = [sys.executable, __file__, "--worker", phase, str(out), "--preset", args.preset]
        cmd += ["--device", args.device, "--steps", str(args.steps), "--warmup", str(args.warmup)]
        cmd += ["--memory-limit-gib", str(args.memory_limit_gib)]
        for item in args.set:
            cmd += ["--set", item]
        env = dict(os.environ)
        src = str(Path(__file__).resolve().parents[1] / "src")
        env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
        if args.threads:
            env["OMP_NUM_THREADS"] = str(args.threads)
        start = time.perf_counter()
        # the phase's own progress and errors go straight to our stderr
        proc = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - start
        if not out.is_file():
            error = f"the phase process ended with status {proc.returncode} (its output is above)"
            return {"phase": phase, "preset": args.preset, "error": error, "wall_seconds": wall}
        row = json.loads(out.read_text())
    row["wall_seconds"] = wall
    return row


def _fmt_mib(mib: float) -> str:
    return f"{mib:,.0f} MiB ({mib / 1024:.1f} GiB)"


def _fmt_time(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds / 3600:.1f} h"
    if seconds >= 60:
        return f"{seconds / 60:.1f} min"
    return f"{seconds:.2f} s"


def _shape_text(shapes: dict) -> str:
    parts = []
    for name, seen in shapes.items():
        if name == "mesh":
            parts.append(f"mesh {seen['faces']} faces")
            continue
        if name == "neus":
            parts.append(f"NeuS {seen['samples']:,.0f} samples")
            continue
        if "frames" not in seen:
            continue
        frames = "×".join(map(str, seen.get("frames", [])))
        unet = "×".join(map(str, seen.get("unet_input", [])))
        parts.append(f"{name}: frames {frames}, UNet {unet}")
    return "; ".join(parts)


def print_table(rows: list[dict], total: float) -> None:
    """The rows as a Markdown table, then the projected total."""
    print(
        "| phase | device | dtype | set-up | step | peak memory | steps in paper | projected | shapes |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|---|")
    for r in rows:
        if "error" in r:
            peak = _fmt_mib(r["peak_memory_mib"]) if "peak_memory_mib" in r else ""
            print(
                f"| {r['phase']} | {r.get('device', '')} | {r.get('dtype', '')} | failed after "
                f"{_fmt_time(r.get('seconds_until_error', r['wall_seconds']))}: {r['error']} "
                f"| | {peak} so far | {r.get('steps_in_preset', '')} | | {_shape_text(r.get('shapes', {}))} |"
            )
            continue
        print(
            f"| {r['phase']} | {r['device']} | {r['dtype']} | {_fmt_time(r['setup_seconds'])} "
            f"| {_fmt_time(r['step_seconds'])} | {_fmt_mib(r['peak_memory_mib'])} "
            f"| {r['steps_in_preset']} | {_fmt_time(r['projected_seconds'])} | {_shape_text(r['shapes'])} |"
        )
    print(
        f"\nprojected full paper run: {_fmt_time(total)} ({total / 3600:.2f} h; "
        f"the paper: about {PAPER_HOURS} h on an RTX A5000, i.e. {total / 3600 / PAPER_HOURS:.1f}x)"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--steps", type=int, default=1, help="timed steps per phase (median)")
    parser.add_argument(
        "--warmup",
        type=int,
        default=None,
        help="untimed steps first (default: 1 on CUDA, 0 on CPU)",
    )
    parser.add_argument(
        "--preset", default="paper-rehearsal", help="paper-rehearsal, paper-lowvram, cpu-tiny, ..."
    )
    parser.add_argument(
        "--phases", default=",".join(PHASES), help="comma-separated subset of neus,refine,dynamic"
    )
    parser.add_argument(
        "--threads", type=int, default=0, help="CPU threads of each phase (0: torch's default)"
    )
    parser.add_argument(
        "--json", type=Path, help="also write the rows and the projection to this file"
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override of every phase, as generate --set (repeatable)",
    )
    parser.add_argument(
        "--memory-limit-gib",
        type=float,
        default=20.0,
        help="CPU only: address-space limit of each phase process, so that a phase that does "
        "not fit fails with its figures instead of exhausting a shared machine (0: none)",
    )
    parser.add_argument(
        "--flops",
        action="store_true",
        help="count FLOPs and bytes per phase and the floor per GPU instead of timing",
    )
    parser.add_argument(
        "--utilization",
        type=Path,
        metavar="TIMINGS_JSON",
        help="counted FLOPs ÷ the step times of this --json ÷ the card's peak, per phase",
    )
    parser.add_argument("--worker", nargs=2, metavar=("PHASE", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.steps < 1:
        parser.error("--steps must be at least 1")
    if args.flops:
        return flops_report(args.preset, args.json)
    if args.utilization:
        return utilization_report(args.utilization, args.json)
    if args.warmup is None:
        args.warmup = 1 if args.device.startswith("cuda") else 0
    if args.worker:
        if args.memory_limit_gib > 0 and not args.device.startswith("cuda"):
            limit = int(args.memory_limit_gib * 2**30)
            resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        import torch

        if args.threads:
            torch.set_num_threads(args.threads)
        phase, out = args.worker
        row = run_phase(phase, args.preset, args.device, args.steps, args.warmup, args.set)
        Path(out).write_text(json.dumps(row))
        return 0

    phases = [p.strip() for p in args.phases.split(",") if p.strip()]
    unknown = [p for p in phases if p not in PHASES]
    if unknown:
        parser.error(f"unknown phase {unknown[0]!r} (known: {', '.join(PHASES)})")
    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            print("error: --device cuda but torch sees no CUDA device", file=sys.stderr)
            return 2
    steps = paper_steps()
    rows = []
    for phase in phases:
        print(f"{phase}: running ({args.preset}, {args.device}) ...", file=sys.stderr, flush=True)
        row = _run_worker(args, phase)
        row["steps_in_preset"] = steps[phase]
        if "error" not in row:
            row["projected_seconds"] = row["step_seconds"] * steps[phase]
            done = (
                f"{_fmt_time(row['step_seconds'])} a step, peak {_fmt_mib(row['peak_memory_mib'])}"
            )
        else:
            done = f"failed: {row['error']}"
        print(f"{phase}: {done}", file=sys.stderr, flush=True)
        rows.append(row)
        if args.json:
            _write_json(args, phases, rows, steps)
    ok = {r["phase"]: r for r in rows if "error" not in r}
    print_table(rows, _total(ok))
    return 0 if len(ok) == len(rows) else 1


def _total(ok: dict[str, dict]) -> float:
    """Projected seconds of a full run from the phases that finished: their steps, plus the
    set-up of the static priors (neus) and of the video prior (dynamic)."""
    total = sum(r["projected_seconds"] for r in ok.values())
    return total + sum(ok[p]["setup_seconds"] for p in ("neus", "dynamic") if p in ok)


def _write_json(args, phases: list[str], rows: list[dict], steps: dict[str, int]) -> None:
    """The rows so far and the projection, atomically (written after every phase)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from textmesh4d.fileio import write_json

    ok = {r["phase"]: r for r in rows if "error" not in r}
    cuda = args.device.startswith("cuda")
    write_json(
        args.json,
        {
            "command": " ".join([Path(sys.executable).name, *sys.argv]),
            "preset": args.preset,
            "device": args.device,
            "steps": args.steps,
            "warmup": args.warmup,
            "overrides": args.set,
            "memory_limit_gib": None if cuda else args.memory_limit_gib,
            "machine": f"{platform.node()} {platform.machine()}, {os.cpu_count()} CPUs",
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "rows": rows,
            "paper_steps": steps,
            "projected_total_seconds": _total(ok),
            "complete": len(ok) == len(phases) == len(PHASES),
            "paper_hours": PAPER_HOURS,
        },
    )


if __name__ == "__main__":
    sys.exit(main())
