"""Benchmark of the differentiable renderer against DEODR.

For latitude/longitude spheres of about 10k, 40k and 160k faces, at 128², 256² and 512²
pixels, and batches of 1 and 16 views (orbit cameras, vertex colors, Lambert shading,
antialiasing on) it measures per frame

- forward: ``render(...)``;
- forward+backward: the same plus the backward pass of a random image gradient w.r.t.
  vertices and vertex colors;
- peak memory: the worker process's peak resident memory above what it held before (CPU),
  or ``torch.cuda.max_memory_allocated`` (CUDA);

Ours renders as a training loop does: every call passes the same ``RenderBuffers``, so the
images go into the memory of the previous call's (``--fresh-buffers``: fresh memory every
call, whose pages the system zeroes first).

Times on CPU are the worker's CPU time (``time.process_time``, one thread by default), so
other load on a shared machine does not inflate them; on CUDA, wall time after a sync.
``--threads N --clock wall`` measures wall time instead, with our compiled CPU path
rendering its views in N threads (``render``'s ``threads``, torch's thread count by
default); DEODR renders in one thread whatever N is.
And, when ``deodr`` imports, DEODR's ``Scene3D.render`` / ``render_backward`` on the same
meshes and views (CPU, one view at a time, its default back-face culling and edge
overdraw antialiasing). Every case runs in a fresh process with the given number of
threads, so memory is per case. Times are the median (``--stat min``: the fastest) of
``--repeats`` runs after a warm-up; the JSON has both. On a shared or virtual machine,
whose neighbours steal time in bursts, the fastest run is the stable statistic.

    python benchmarks/render.py                  # full table (a few minutes)
    python benchmarks/render.py --quick          # 10k faces, 128² and 256², batch 1 and 16
    python benchmarks/render.py --faces 10000 --resolutions 512 --batches 16   # one case
    python benchmarks/render.py --rounds 3 --stat min  # steadier on a shared machine
    python benchmarks/render.py --json out.json
    python benchmarks/render.py --device cuda    # CUDA, when present
    python benchmarks/render.py --backend torch  # the PyTorch rasterizer on CPU (numba: compiled)
    python benchmarks/render.py --cull-backfaces # ours without faces seen from behind, as DEODR
    python benchmarks/render.py --fresh-buffers  # ours without a RenderBuffers pool
    python benchmarks/render.py --threads 2 --clock wall   # wall time, views in 2 threads
    python benchmarks/render.py --texture 256    # ours textured (mip-mapped 256² texture, gradients
                                                 # w.r.t. vertices and texels); no DEODR column
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

# (n_lat, n_lon) of the sphere: 2·n_lon·(n_lat − 1) faces.
MESHES = {10_000: (51, 98), 40_000: (101, 198), 160_000: (201, 398)}
FULL_CASES = [(f, r, b) for f in MESHES for r in (128, 256, 512) for b in (1, 16)]
QUICK_CASES = [(10_000, r, b) for r in (128, 256) for b in (1, 16)]


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _timed(fn, repeats: int, clock=time.perf_counter) -> tuple[float, float]:
    fn()  # warm-up: first-call allocations
    times = []
    for _ in range(repeats):
        start = clock()
        fn()
        times.append(clock() - start)
    return statistics.median(times), min(times)


def _scene(target_faces: int, resolution: int, batch: int, device: str):
    import torch

    from textmesh4d.geometry.primitives import uv_sphere
    from textmesh4d.render import Cameras

    n_lat, n_lon = MESHES[target_faces]
    vertices, faces = uv_sphere(n_lat, n_lon, radius=0.8)
    g = torch.Generator().manual_seed(0)
    colors = torch.rand(vertices.shape[0], 3, generator=g)
    cams = Cameras.orbit(
        torch.linspace(-10.0, 30.0, batch),
        torch.linspace(0.0, 330.0, batch),
        2.5,
        40.0,
        (resolution, resolution),
    )
    return vertices.to(device), faces.to(device), colors.to(device), cams.to(device)


def _worker(
    method: str,
    target_faces: int,
    resolution: int,
    batch: int,
    repeats: int,
    device: str,
    backend: str = "auto",
    cull: bool = False,
    texture: int = 0,
    fresh: bool = False,
    wall: bool = False,
) -> dict:
    import torch

    vertices, faces, colors, cams = _scene(target_faces, resolution, batch, device)
    compiled = backend != "torch" and not device.startswith("cuda")
    if method == "ours" and compiled and importlib.util.find_spec("numba") is not None:
        # numba and LLVM are libraries loaded once per process, not per-case memory
        importlib.import_module("textmesh4d.render.cpu_kernels")
    before = _peak_rss_mib()
    # on CPU the worker's own CPU time: other load on a shared machine does not count
    clock = time.perf_counter if device.startswith("cuda") or wall else time.process_time
    if method == "ours":
        from textmesh4d.render import RenderBuffers, render

        options = {"shading": "lambert", "cull_backfaces": cull, "backend": backend}
        if not fresh:
            options["buffers"] = RenderBuffers()
        # the albedo, with a gradient in forward_backward: vertex colors or a texture
        albedo_arg, albedo = "vertex_colors", colors
        if texture:
            # per-vertex uvs of the sphere's xy (no seam); one texture for all views
            options["uvs"] = (vertices[:, :2] * 0.5 + 0.5).clamp(0.0, 1.0)
            tex = torch.rand(1, texture, texture, 3, generator=torch.Generator().manual_seed(2))
            albedo_arg, albedo = "texture", tex.to(device)

        def forward():
            with torch.no_grad():
                render(vertices, faces, cams, **{albedo_arg: albedo}, **options)

        grad = torch.rand(
            batch, resolution, resolution, 3, generator=torch.Generator().manual_seed(1)
        ).to(device)

        def forward_backward():
            v = vertices.clone().requires_grad_(True)
            a = albedo.clone().requires_grad_(True)
            out = render(v, faces, cams, **{albedo_arg: a}, **options)
            out.rgb.backward(grad)

        sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
        if device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        t_fwd = _timed(lambda: (forward(), sync()), repeats, clock)
        t_both = _timed(lambda: (forward_backward(), sync()), repeats, clock)
        if device.startswith("cuda"):
            peak = torch.cuda.max_memory_allocated() / 2**20
        else:
            peak = _peak_rss_mib() - before
    else:
        import numpy as np
        from deodr.differentiable_renderer import Camera, Scene3D
        from deodr.triangulated_mesh import ColoredTriMesh

        mesh = ColoredTriMesh(
            faces.cpu().numpy(),
            vertices.cpu().double().numpy(),
            colors=colors.cpu().double().numpy(),
        )
        scene = Scene3D(sigma=1)
        scene.set_mesh(mesh)
        scene.set_background_color(np.ones(3))
        scene.set_light(light_directional=np.array([0.0, 0.0, 0.7]), light_ambient=0.3)
        ext = cams.extrinsics("opencv")[:, :3].cpu().double().numpy()
        k = cams.intrinsics().cpu().double().numpy()
        views = [Camera(ext[i], k[i], resolution, resolution) for i in range(batch)]
        grad = np.random.default_rng(1).random((resolution, resolution, 3))

        def forward():
            for cam in views:
                scene.render(cam)

        def forward_backward():
            for cam in views:
                scene.render(cam)
                scene.clear_gradients()
                scene.render_backward(grad)

        t_fwd = _timed(forward, repeats, clock)
        t_both = _timed(forward_backward, repeats, clock)
        peak = _peak_rss_mib() - before
    return {
        "forward_ms_per_frame_min": 1000.0 * t_fwd[1] / batch,
        "forward_backward_ms_per_frame_min": 1000.0 * t_both[1] / batch,
        "forward_ms_per_frame_median": 1000.0 * t_fwd[0] / batch,
        "forward_backward_ms_per_frame_median": 1000.0 * t_both[0] / batch,
        "method": method,
        "faces": int(faces.shape[0]),
        "resolution": resolution,
        "batch": batch,
        "device": device,
        "backend": backend if method == "ours" else "deodr",
        "cull_backfaces": cull if method == "ours" else True,
        "texture": texture if method == "ours" else 0,
        "buffers": ("fresh" if fresh else "pool") if method == "ours" else None,
        "clock": "wall" if device.startswith("cuda") or wall else "cpu",
        "peak_mib": peak,
    }


def _run_case(method: str, target_faces: int, resolution: int, batch: int, args) -> dict | None:
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        method,
        str(target_faces),
        str(resolution),
        str(batch),
    ]
    cmd += ["--repeats", str(args.repeats), "--threads", str(args.threads), "--device", args.device]
    cmd += ["--backend", args.backend] + (["--cull-backfaces"] if args.cull_backfaces else [])
    cmd += ["--texture", str(args.texture)] + (["--fresh-buffers"] if args.fresh_buffers else [])
    cmd += ["--clock", args.clock]
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    src = str(Path(__file__).resolve().parents[1] / "src")
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        print(
            f"  {method} {target_faces} {resolution}² B={batch} failed:\n{done.stderr.strip()[-800:]}",
            file=sys.stderr,
        )
        return None
    result = json.loads(done.stdout.strip().splitlines()[-1])
    for key in ("forward_ms_per_frame", "forward_backward_ms_per_frame"):
        result[key] = result[f"{key}_{args.stat}"]
    return result


def _deodr_available() -> bool:
    try:
        import deodr  # noqa: F401
    except Exception:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10k faces at 128² and 256² only")
    parser.add_argument(
        "--faces",
        type=int,
        nargs="+",
        choices=sorted(MESHES),
        help="only these mesh sizes (default: all of the table)",
    )
    parser.add_argument(
        "--resolutions", type=int, nargs="+", help="only these image sizes (of 128, 256, 512)"
    )
    parser.add_argument("--batches", type=int, nargs="+", help="only these batch sizes (of 1, 16)")
    parser.add_argument("--json", type=Path, help="also write the results to this JSON file")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per case")
    parser.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="run the whole table this many times; each case keeps its fastest round",
    )
    parser.add_argument(
        "--stat",
        choices=("median", "min"),
        default="median",
        help="what the table shows of the timed runs (the JSON has both)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads per worker (also our compiled CPU path's threads over the views)",
    )
    parser.add_argument(
        "--clock",
        choices=("cpu", "wall"),
        default="cpu",
        help="CPU time of the worker (all its threads) or wall time (CUDA: always wall)",
    )
    parser.add_argument("--device", default="cpu", help="device of our renderer (cpu, cuda)")
    parser.add_argument(
        "--backend",
        choices=("auto", "torch", "numba"),
        default="auto",
        help="our renderer's backend (auto: numba on CPU when importable)",
    )
    parser.add_argument(
        "--cull-backfaces",
        action="store_true",
        help="our renderer skips faces seen from behind, as DEODR does by default",
    )
    parser.add_argument(
        "--texture",
        type=int,
        default=0,
        metavar="N",
        help="ours with a random N×N texture (mip-mapped; gradients w.r.t. vertices and "
        "texels) instead of vertex colors; DEODR is then not run (no texture gradients)",
    )
    parser.add_argument(
        "--fresh-buffers",
        action="store_true",
        help="ours without a RenderBuffers pool: every call's images on fresh memory",
    )
    parser.add_argument("--no-deodr", action="store_true", help="skip DEODR even when installed")
    parser.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        import torch

        torch.set_num_threads(args.threads)
        method, faces, res, batch = args.worker
        print(
            json.dumps(
                _worker(
                    method,
                    int(faces),
                    int(res),
                    int(batch),
                    args.repeats,
                    args.device,
                    args.backend,
                    args.cull_backfaces,
                    args.texture,
                    args.fresh_buffers,
                    args.clock == "wall",
                )
            )
        )
        return 0

    cases = [
        (f, r, b)
        for f, r, b in (QUICK_CASES if args.quick else FULL_CASES)
        if (args.faces is None or f in args.faces)
        and (args.resolutions is None or r in args.resolutions)
        and (args.batches is None or b in args.batches)
    ]
    if not cases:
        parser.error("no case of the table matches --faces/--resolutions/--batches")
    with_deodr = _deodr_available() and not args.no_deodr and not args.texture
    if args.texture:
        print(
            "--texture: timing our renderer only (DEODR has no texture gradients)", file=sys.stderr
        )
    elif not with_deodr:
        print(
            "DEODR is not importable (pip install deodr): timing our renderer only", file=sys.stderr
        )
    rows: list[dict] = []
    header = (
        f"{'faces':>7} {'res':>5} {'B':>3} | {'fwd ms/f':>9} {'f+b ms/f':>9} {'peak MiB':>9}"
        f" | {'DEODR fwd':>9} {'DEODR f+b':>9} | {'fwd ratio':>9} {'f+b ratio':>9}"
    )
    print(f"renderer benchmark: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"{args.threads} thread(s), device {args.device}, backend {args.backend}, "
          f"{'back faces culled' if args.cull_backfaces else 'both windings drawn'}, "
          f"{f'{args.texture}² texture' if args.texture else 'vertex colors'}, "
          f"{'fresh images' if args.fresh_buffers else 'images from a RenderBuffers pool'}, "
          f"{args.clock} time, {args.stat} of {args.repeats} runs, "
          f"best of {args.rounds} round(s)")  # fmt: skip
    print(header)
    print("-" * len(header))
    # each round runs every case (ours, then DEODR once per mesh and size: its per-frame cost
    # does not depend on the batch); a case keeps its fastest round, time by time
    best: dict[tuple, dict] = {}
    best_deodr: dict[tuple[int, int], dict] = {}
    times = ("forward_ms_per_frame", "forward_backward_ms_per_frame")
    for round_ in range(args.rounds):
        if args.rounds > 1:
            print(f"round {round_ + 1} of {args.rounds}", file=sys.stderr)
        done_deodr: set[tuple[int, int]] = set()
        for target, res, batch in cases:
            ours = _run_case("ours", target, res, batch, args)
            if ours is not None:
                kept = best.setdefault((target, res, batch), ours)
                for key in times:
                    kept[key] = min(kept[key], ours[key])
            if with_deodr and (target, res) not in done_deodr:
                done_deodr.add((target, res))
                ref = _run_case("deodr", target, res, min(batch, 4), args)
                if ref is not None:
                    kept = best_deodr.setdefault((target, res), ref)
                    for key in times:
                        kept[key] = min(kept[key], ref[key])
    for target, res, batch in cases:
        if (target, res, batch) not in best:
            continue
        row = dict(best[target, res, batch])
        ref = best_deodr.get((target, res))
        if ref:
            row["deodr_forward_ms_per_frame"] = ref["forward_ms_per_frame"]
            row["deodr_forward_backward_ms_per_frame"] = ref["forward_backward_ms_per_frame"]
            row["deodr_peak_mib"] = ref["peak_mib"]
        rows.append(row)
        fmt = lambda x: f"{x:9.1f}" if x is not None else f"{'—':>9}"  # noqa: E731
        d_f = row.get("deodr_forward_ms_per_frame")
        d_b = row.get("deodr_forward_backward_ms_per_frame")
        print(
            f"{row['faces']:>7} {res:>4}² {batch:>3} | {fmt(row['forward_ms_per_frame'])} "
            f"{fmt(row['forward_backward_ms_per_frame'])} {fmt(row['peak_mib'])} | {fmt(d_f)} {fmt(d_b)} | "
            + (
                f"{row['forward_ms_per_frame'] / d_f:9.2f} {row['forward_backward_ms_per_frame'] / d_b:9.2f}"
                if d_f
                else ""
            )
        )
    if args.json:
        from textmesh4d.fileio import write_json

        write_json(
            args.json,
            {
                "threads": args.threads,
                "clock": args.clock,
                "device": args.device,
                "backend": args.backend,
                "cull_backfaces": args.cull_backfaces,
                "texture": args.texture,
                "buffers": "fresh" if args.fresh_buffers else "pool",
                "stat": args.stat,
                "repeats": args.repeats,
                "rounds": args.rounds,
                "cases": rows,
            },
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
