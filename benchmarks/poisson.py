"""Benchmark of the batched Poisson solve against a per-frame SciPy reference.

For tori of about 10k, 40k and 160k faces (and the 70k-face, 16-frame case of the
project's speed target) and L = 1, 16, 64 frames it measures

- setup: building the solver (assembly + factorization);
- forward: ``PoissonSolver.solve`` of L random Jacobian fields (float32, autograd on);
- forward+backward: the same plus the backward pass of a random output gradient;
- peak memory: the worker process's peak resident memory above what it held before setup;

and the same for a straightforward reference: the same pinned system factored once with
``scipy.sparse.linalg.splu`` (default options), then one frame at a time: right-hand side
GᵀMJ, solve, centring; backward: centring, solve, MG·y. Every case runs in a fresh
process (so peak memory is per case) with the given number of threads.

    PYTHONPATH=src python benchmarks/poisson.py           # full table (about 5 minutes)
    PYTHONPATH=src python benchmarks/poisson.py --quick   # 10k faces, L = 1 and 16
    PYTHONPATH=src python benchmarks/poisson.py --case 70000:16 --json out.json
    PYTHONPATH=src python benchmarks/poisson.py --case 70000:16 --repeats 7 --stat min --clock cpu
    PYTHONPATH=src python benchmarks/poisson.py --case bunny:16 --rounds 3 --stat min --clock cpu
    PYTHONPATH=src python benchmarks/poisson.py --quick --device cuda   # ours on CUDA tensors

``--device cuda`` runs our solver on CUDA tensors (cholespy's CUDA solver; the reference
stays SciPy on the CPU), timed in wall time after a synchronize, and adds ``cuda_peak_mib``
(``torch.cuda.max_memory_allocated``) to our rows.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

# (n_major, n_minor) of the torus: 2·n_major·n_minor faces.
MESHES = {10_000: (100, 50), 40_000: (200, 100), 70_000: (264, 132), 160_000: (400, 200)}
FULL_CASES = [(f, frames) for f in (10_000, 40_000, 160_000) for frames in (1, 16, 64)]
FULL_CASES.insert(6, (70_000, 16))
QUICK_CASES = [(10_000, 1), (10_000, 16)]
SCANS = {"bunny": 2}
"""Scanned meshes by name: the Stanford bunny of the npm package ``bunny`` (viewer/
node_modules, 3,674 faces as shipped), split 1 → 4 this many times (58,784 faces): the scan's
irregular connectivity and vertex order at the size of the speed target."""
VIEWER = Path(__file__).resolve().parents[1] / "viewer"


def _subdivide(vertices, faces):
    """Each triangle split into 4 at its edge midpoints (shared edges share the midpoint);
    new vertices follow the old, numbered by edge in order of first use."""
    import torch

    edges = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).sort(1).values
    unique, inverse = torch.unique(edges, dim=0, return_inverse=True)
    mid = (vertices[unique[:, 0]] + vertices[unique[:, 1]]) / 2
    m = inverse.view(3, -1) + len(vertices)
    a, b, c = faces.T
    new = torch.stack(
        [
            torch.stack(t, 1)
            for t in ((a, m[0], m[2]), (m[0], b, m[1]), (m[2], m[1], c), (m[0], m[1], m[2]))
        ]
    )
    return torch.cat([vertices, mid]), new.transpose(0, 1).reshape(-1, 3)


def scanned_mesh(name: str):
    """(vertices (V,3) float32, faces (F,3) int64) of a scan of :data:`SCANS`."""
    import torch

    if not (VIEWER / "node_modules" / name).is_dir():
        raise SystemExit(f"the {name} mesh comes from npm: run `make viewer` (npm ci in viewer/)")
    dump = subprocess.run(
        ["node", "-e", f"process.stdout.write(JSON.stringify(require('{name}')))"],
        cwd=VIEWER,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    data = json.loads(dump)
    vertices = torch.tensor(data["positions"], dtype=torch.float32)
    faces = torch.tensor(data["cells"], dtype=torch.int64)
    for _ in range(SCANS[name]):
        vertices, faces = _subdivide(vertices, faces)
    return vertices, faces


def _rss_mib() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _timed(fn, repeats: int, stat: str = "median", clock: str = "wall") -> float:
    """Median (``stat="min"``: fastest) seconds of ``repeats`` calls after one warm-up; one
    call when the warm-up took over a second (long cases are stable and would dominate the
    run time). ``clock="cpu"``: the process's CPU time, which leaves out the time the
    process waits for a core on a loaded machine (the work is single-threaded)."""
    timer = time.process_time if clock == "cpu" else time.perf_counter
    start = time.perf_counter()
    fn()  # warm-up: first-call allocations and lazy initialization
    if time.perf_counter() - start > 1.0:
        repeats = 1
    times = []
    for _ in range(repeats):
        start = timer()
        fn()
        times.append(timer() - start)
    return min(times) if stat == "min" else statistics.median(times)


def _worker(
    method: str,
    target_faces: int,
    frames: int,
    repeats: int,
    stat: str,
    clock: str,
    device: str = "cpu",
) -> dict:
    import numpy as np
    import scipy.sparse
    import scipy.sparse.linalg
    import torch

    from textmesh4d.geometry import PoissonSolver, operators, primitives

    torch.manual_seed(0)
    if target_faces in SCANS:
        vertices, faces = scanned_mesh(target_faces)
    else:
        vertices, faces = primitives.torus(*MESHES[target_faces])
    num_vertices, num_faces = len(vertices), len(faces)
    jac = torch.eye(3) + 0.1 * torch.randn(frames, num_faces, 3, 3)
    grad_out = torch.randn(frames, num_vertices, 3)
    baseline = _rss_mib()
    on_cuda = torch.device(device).type == "cuda"
    clock = "wall" if on_cuda else clock  # GPU work is not the process's CPU time

    def sync():
        if on_cuda:
            torch.cuda.synchronize()

    result = {"method": method, "faces": num_faces, "vertices": num_vertices, "frames": frames}

    if method == "batched":
        vertices, faces, jac, grad_out = (t.to(device) for t in (vertices, faces, jac, grad_out))
        start = time.perf_counter()
        solver = PoissonSolver(vertices, faces)
        sync()
        result["setup_s"] = time.perf_counter() - start
        result["backend"] = solver.backend + (f" on {device}" if on_cuda else "")

        def forward():
            out = solver.solve(jac.requires_grad_())
            sync()
            return out

        def forward_backward():
            j = jac.detach().requires_grad_()
            solver.solve(j).backward(grad_out)
            sync()
            return j.grad

    else:
        start = time.perf_counter()
        rest = vertices.double()
        labels = operators.connected_components(faces, num_vertices).numpy()
        pinned = np.unique(labels, return_index=True)[1]
        lap = operators.cotangent_laplacian(rest, faces)
        i, j = lap.indices().numpy()
        values = lap.values().numpy().copy()
        values[np.isin(i, pinned) | np.isin(j, pinned)] = 0.0
        values[(i == j) & np.isin(i, pinned)] = 1.0
        system = scipy.sparse.csc_matrix((values, (i, j)), shape=lap.shape)
        lu = scipy.sparse.linalg.splu(system)
        grad_op = operators.gradient_operator_scipy(rest, faces)
        areas = operators.face_areas(rest, faces).numpy().repeat(3)
        weighted_grad = scipy.sparse.diags(areas) @ grad_op
        divergence = weighted_grad.T.tocsr()
        weighted_grad = weighted_grad.tocsr()
        vertex_area = operators.vertex_areas(rest, faces).numpy()
        weights = vertex_area / np.bincount(labels, vertex_area)[labels]
        result["setup_s"] = time.perf_counter() - start
        result["backend"] = "scipy splu, per frame"

        num_components = int(labels.max()) + 1

        def component_sums(x):
            return np.stack(
                [np.bincount(labels, x[:, c], minlength=num_components) for c in range(3)], 1
            )

        rest_centroid = component_sums(weights[:, None] * rest.numpy())

        def centre(x):
            return x - component_sums(weights[:, None] * x)[labels]

        def centre_adjoint(g):
            return g - weights[:, None] * component_sums(g)[labels]

        def forward():
            out = []
            for frame in jac.detach():
                cols = frame.double().transpose(1, 2).reshape(-1, 3).numpy()
                b = divergence @ cols
                b[pinned] = 0.0
                out.append(torch.from_numpy(centre(lu.solve(b)) + rest_centroid[labels]).float())
            return torch.stack(out)

        def forward_backward():
            forward()
            grads = []
            for g in grad_out:
                h = centre_adjoint(g.double().numpy())
                h[pinned] = 0.0
                y = weighted_grad @ lu.solve(h)  # (3F,3): rows (f,k), columns c
                grads.append(
                    torch.from_numpy(y.reshape(num_faces, 3, 3).transpose(0, 2, 1)).float()
                )
            return torch.stack(grads)

    # Both methods see the same seeded inputs: equal checksums show they solve the same problem.
    result["checksum"] = float((forward().double() * grad_out.double()).sum())
    result["forward_s"] = _timed(forward, repeats, stat, clock)
    result["forward_backward_s"] = _timed(forward_backward, repeats, stat, clock)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    result["peak_mib"] = peak - baseline
    if on_cuda:
        result["cuda_peak_mib"] = torch.cuda.max_memory_allocated() / 2**20
    return result


def _run_case(
    method: str,
    faces: int,
    frames: int,
    repeats: int,
    threads: int,
    stat: str,
    clock: str,
    device: str = "cpu",
) -> dict:
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = str(threads)
    src = str(Path(__file__).resolve().parents[1] / "src")
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    args = json.dumps(
        {
            "method": method,
            "faces": faces,
            "frames": frames,
            "repeats": repeats,
            "threads": threads,
            "stat": stat,
            "clock": clock,
            "device": device,
        }
    )
    proc = subprocess.run(
        [sys.executable, __file__, "--worker", args],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(
            f"{method} {faces} faces × {frames} frames failed:\n{proc.stderr[-2000:]}"
        )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _table(rows: list[dict]) -> str:
    head = (
        "| round | faces | L | setup s (ours / ref) | forward s (ours / ref) | speed-up | "
        "fwd+bwd s (ours / ref) | speed-up | peak MiB (ours / ref) |\n"
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    )
    lines = [head]
    for r in rows:
        o, s = r["batched"], r["reference"]
        lines.append(
            f"| {r.get('round', 1)} | {o['faces']} | {o['frames']} | {o['setup_s']:.3f} / {s['setup_s']:.3f} | "
            f"{o['forward_s']:.3f} / {s['forward_s']:.3f} | {s['forward_s'] / o['forward_s']:.1f}× | "
            f"{o['forward_backward_s']:.3f} / {s['forward_backward_s']:.3f} | "
            f"{s['forward_backward_s'] / o['forward_backward_s']:.1f}× | "
            f"{o['peak_mib']:.0f} / {s['peak_mib']:.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="only 10k faces, L = 1 and 16")
    parser.add_argument("--json", type=Path, help="also write the results to this JSON file")
    parser.add_argument("--force", action="store_true", help="overwrite an existing --json file")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per case (median)")
    parser.add_argument(
        "--threads", type=int, default=1, help="threads per worker (BLAS, OpenMP, torch)"
    )
    parser.add_argument(
        "--stat",
        choices=("median", "min"),
        default="median",
        help="statistic of the timed runs (min: the fastest, steadier on a shared machine)",
    )
    parser.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="wall time, or the worker's CPU time (leaves out waits for a core)",
    )
    parser.add_argument(
        "--case",
        action="append",
        metavar="FACES:FRAMES",
        help=f"run only this case (repeatable); FACES one of {sorted(MESHES)}, or a scan: "
        f"{', '.join(SCANS)}",
    )
    parser.add_argument(
        "--device", default="cpu", help="device of our solver (cpu, cuda); the reference is SciPy"
    )
    parser.add_argument(
        "--rounds", type=int, default=1, help="rounds of every case, ours then the reference each"
    )
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        spec = json.loads(args.worker)
        import torch

        torch.set_num_threads(spec["threads"])
        print(
            json.dumps(
                _worker(
                    spec["method"],
                    spec["faces"],
                    spec["frames"],
                    spec["repeats"],
                    spec.get("stat", "median"),
                    spec.get("clock", "wall"),
                    spec.get("device", "cpu"),
                )
            )
        )
        return

    from tqdm import tqdm

    from textmesh4d.fileio import check_writable, write_json

    if args.json:
        check_writable(args.json, args.force)
    cases = QUICK_CASES if args.quick else FULL_CASES
    if args.case:
        try:
            cases = [
                (m if m in SCANS else int(m), int(n)) for m, n in (c.split(":") for c in args.case)
            ]
        except ValueError:
            parser.error("--case takes FACES:FRAMES, e.g. 70000:16 or bunny:16")
        if any(c[0] not in MESHES and c[0] not in SCANS or c[1] < 1 for c in cases):
            parser.error(
                f"--case FACES:FRAMES with FACES one of {sorted(MESHES)} or {sorted(SCANS)}, FRAMES ≥ 1"
            )
    repeats = 1 if args.quick else args.repeats
    rows = []
    # rounds alternate ours and the reference, so that a shared machine's load hits both alike
    runs = [(r, c) for r in range(args.rounds) for c in cases]
    for round_, (faces, frames) in tqdm(runs, desc="poisson benchmark", unit="case"):
        row = {
            m: _run_case(
                m, faces, frames, repeats, args.threads, args.stat, args.clock, args.device
            )
            for m in ("batched", "reference")
        }
        row["round"] = round_ + 1
        rows.append(row)
    for r in rows:
        a, b = r["batched"]["checksum"], r["reference"]["checksum"]
        r["checksum_rel_diff"] = abs(a - b) / max(abs(a), 1e-30)
        if r["checksum_rel_diff"] > 1e-5:
            print(
                f"warning: outputs differ at {r['batched']['faces']} faces: {r['checksum_rel_diff']:.2e}"
            )
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, {args.threads} thread(s)/worker"
    print(
        f"\n{machine}; {args.clock} time, {args.stat} of {repeats} run(s) after one warm-up"
        " (1 run if over 1 s)\n"
    )
    print(_table(rows))
    if args.json:
        write_json(
            args.json,
            {
                "machine": machine,
                "repeats": repeats,
                "threads": args.threads,
                "stat": args.stat,
                "clock": args.clock,
                "rounds": args.rounds,
                "command": " ".join([Path(sys.executable).name, *sys.argv]),
                "cases": rows,
            },
        )


if __name__ == "__main__":
    main()
