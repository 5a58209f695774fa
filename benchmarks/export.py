"""Benchmark of the 4D-mesh exports: a 200k-face × 64-frame sequence written to each format.

The sequence is a textured plane (about 100k vertices, a 512² texture) under a traveling
wave. For each format it measures, in a fresh process:

- time: the writer's wall-clock time;
- peak memory: the process's peak resident memory (VmHWM, reset just before the write
  through /proc/self/clear_refs) above its resident memory then (the sequence already
  resident, libraries loaded by a warm-up write of a tiny sequence), and that as a
  multiple of the per-frame
  data (L·V·3 float32): the writers stream frames, so this stays at or below one copy;
- file size: the output (all files of it: the OBJ folder, USD's texture beside it);
- read: the time ``read_sequence`` takes to load it back (GLB, USD, OBJ).

    python benchmarks/export.py                  # 200k faces × 64 frames (a few minutes)
    python benchmarks/export.py --quick          # 20k faces × 16 frames
    python benchmarks/export.py --json out.json  # also write the results as JSON
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

FORMATS = ("glb", "usd", "obj", "mp4", "gif", "png")
READABLE = ("glb", "usd", "obj")
FULL = {"grid": 316, "frames": 64}  # 2·316² = 199,712 faces
QUICK = {"grid": 100, "frames": 16}  # 20,000 faces


def _status_mib(key: str) -> float:
    with open("/proc/self/status") as fh:
        line = next(ln for ln in fh if ln.startswith(key + ":"))
    return int(line.split()[1]) / 1024.0


def _reset_peak() -> float:
    """Reset the kernel's peak-RSS mark (Linux ≥ 4.0) and return the current RSS in MiB."""
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")
    return _status_mib("VmRSS")


def _size_mib(path: Path) -> float:
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    if path.suffix == ".usd":
        files.append(path.with_name(f"{path.stem}_texture.png"))
    return sum(p.stat().st_size for p in files) / 2**20


def _worker(fmt: str, grid: int, frames: int, out: Path) -> dict:
    import math

    import torch

    from textmesh4d.export import MeshSequence, PreviewConfig, write_all
    from textmesh4d.geometry.mesh import Mesh
    from textmesh4d.geometry.primitives import grid_uv

    v, f, uvs, uv_faces = grid_uv(grid, grid)
    r, c = torch.meshgrid(torch.arange(512), torch.arange(512), indexing="ij")
    texture = (((r // 32) + (c // 32)) % 2).float()[..., None].repeat(1, 1, 3) * 0.8 + 0.1
    positions = torch.empty(frames, len(v), 3)  # filled in place: no second copy at any time
    for i in range(frames):
        positions[i, :, :2] = v[:, :2]
        positions[i, :, 2] = 0.2 * torch.sin(3.0 * v[:, 0] + 2 * math.pi * i / frames)
    seq = MeshSequence(Mesh(v, f, uvs, uv_faces, texture), positions, fps=24.0)
    frame_mib = positions.numel() * 4 / 2**20
    # warm-up on a tiny sequence: libraries (pxr's plugins, ffmpeg, the renderer) load here,
    # so the measured peak is the writer's working memory
    tv, tf, tuv, tuf = grid_uv(2, 2)
    tiny = MeshSequence(Mesh(tv, tf, tuv, tuf, texture[:8, :8].clone()), tv[None].repeat(2, 1, 1))
    write_all(
        tiny, out / "warm-up", formats=(fmt,), preview=PreviewConfig(resolution=256), force=True
    )
    before = _reset_peak()
    start = time.perf_counter()
    paths = write_all(seq, out, formats=(fmt,), preview=PreviewConfig(resolution=256), force=True)
    seconds = time.perf_counter() - start
    extra = max(_status_mib("VmHWM") - before, 0.0)
    read_s = None
    if fmt in READABLE:
        from textmesh4d.export import read_sequence

        start = time.perf_counter()
        back = read_sequence(paths[fmt])
        read_s = round(time.perf_counter() - start, 3)
        assert back.frames.shape == positions.shape
    return {
        "format": fmt,
        "faces": len(f),
        "vertices": len(v),
        "frames": frames,
        "seconds": round(seconds, 3),
        "peak_extra_mib": round(extra, 1),
        "frame_data_mib": round(frame_mib, 1),
        "extra_per_frame_data": round(extra / frame_mib, 3),
        "size_mib": round(_size_mib(paths[fmt]), 2),
        "read_seconds": read_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="20k faces × 16 frames")
    parser.add_argument("--json", type=Path, help="write the results to this JSON file")
    parser.add_argument(
        "--formats",
        default=",".join(FORMATS),
        help="comma-separated subset of " + ",".join(FORMATS),
    )
    parser.add_argument(
        "--threads", type=int, default=2, help="torch threads (the renderer of the previews)"
    )
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    size = QUICK if args.quick else FULL
    if args.worker:
        import torch

        torch.set_num_threads(args.threads)
        print(json.dumps(_worker(args.worker, size["grid"], size["frames"], args.out)))
        return

    rows = []
    with tempfile.TemporaryDirectory(prefix="textmesh4d-export-bench-") as tmp:
        for fmt in args.formats.split(","):
            cmd = [
                sys.executable,
                __file__,
                "--worker",
                fmt,
                "--out",
                str(Path(tmp) / fmt),
                "--threads",
                str(args.threads),
            ]
            cmd += ["--quick"] if args.quick else []
            env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
            done = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
            if done.returncode != 0:
                sys.exit(f"{fmt}: worker failed\n{done.stderr}")
            rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
            r = rows[-1]
            print(
                f"{fmt:>4}: {r['seconds']:8.2f} s  peak +{r['peak_extra_mib']:7.1f} MiB "
                f"({r['extra_per_frame_data']:.2f}× frame data)  {r['size_mib']:8.2f} MiB"
                + (f"  read {r['read_seconds']:.2f} s" if r["read_seconds"] is not None else ""),
                flush=True,
            )
    first = rows[0]
    print(
        f"sequence: {first['faces']} faces, {first['vertices']} vertices, {first['frames']} frames, frame data {first['frame_data_mib']} MiB"
    )
    if args.json:
        meta = {
            "machine": platform.platform(),
            "cpus": os.cpu_count(),
            "threads": args.threads,
            "quick": args.quick,
        }
        args.json.write_text(json.dumps({"meta": meta, "results": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
