"""Benchmark of the skinning decomposition (``textmesh4d rig``): time and error per bone count.

The input is a demo run directory (``--run``, e.g. the output of
``textmesh4d demo --scene flag``: the fitted frames), or the ground-truth frames of a
built-in scene (``--scene``, default ``flag``; 12 frames). For each bone count it runs
:func:`~textmesh4d.export.rig.rig_sequence` ``--repeat`` times and reports the fastest
wall time (clustering, Dem Bones, pruning, evaluation), the bones kept, the RMSE and the
maximum vertex error relative to the bounding-box diagonal. It also reports the process's
CPU time of that fastest run (all threads): with ``--threads 1`` on a busy machine it is
closer to the run's own cost than the wall time.

    python benchmarks/rig.py                                  # the flag scene, 4-32 bones
    python benchmarks/rig.py --run out/flag --bones 16        # a demo's output
    python benchmarks/rig.py --scene flapping --bones 3 6     # rigid parts
    python benchmarks/rig.py --threads 1 --json rig.json      # one solver thread; JSON too
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, help="a run directory or animation file")
    parser.add_argument("--scene", default="flag", help="built-in scene when no --run")
    parser.add_argument("--bones", type=int, nargs="+", default=[4, 8, 16, 32])
    parser.add_argument("--max-influences", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--threads", type=int, default=0, help="solver threads (0: default)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()

    from textmesh4d.export import MeshSequence
    from textmesh4d.export.rig import RigConfig, rig_sequence
    from textmesh4d.export.rig_cli import load_rig_input

    if args.run is not None:
        sequence, source = load_rig_input(args.run), str(args.run)
    else:
        from textmesh4d.dynamic.scenes import load_scene

        scene = load_scene(args.scene, 12)
        sequence = MeshSequence(scene.mesh, scene.gt_frames)
        source = f"{args.scene} scene (ground truth)"
    print(f"{source}: {sequence.num_frames} frames, {sequence.num_vertices} vertices")
    print(f"{'bones':>5} {'kept':>5} {'seconds':>8} {'CPU s':>8} {'RMSE %':>9} {'max %':>9}")
    rows = []
    for bones in args.bones:
        config = RigConfig(
            bones=bones,
            max_influences=args.max_influences,
            iterations=args.iterations,
            threads=args.threads,
        )
        times, rig = [], None
        for _ in range(args.repeat):
            start, cpu = time.perf_counter(), time.process_time()
            rig = rig_sequence(sequence, config)
            times.append((time.perf_counter() - start, time.process_time() - cpu))
        fastest = min(times)
        row = {
            "bones": bones,
            "kept": rig.num_bones,
            "seconds": fastest[0],
            "cpu_seconds": fastest[1],
            "rmse": rig.error.rmse,
            "max": rig.error.max,
        }
        rows.append(row)
        print(
            f"{bones:>5} {rig.num_bones:>5} {row['seconds']:>8.2f} {row['cpu_seconds']:>8.2f} "
            f"{100 * row['rmse']:>9.3g} "
            f"{100 * row['max']:>9.3g}"
        )
    if args.json:
        info = {
            "source": source,
            "frames": sequence.num_frames,
            "vertices": sequence.num_vertices,
            "max_influences": args.max_influences,
            "iterations": args.iterations,
            "threads": args.threads,
            "repeat": args.repeat,
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "load_average": os.getloadavg(),
            "rows": rows,
        }
        args.json.write_text(json.dumps(info, indent=2) + "\n")


if __name__ == "__main__":
    main()
