"""Noisy-guidance benchmark: face-domain deformation with LGSR against per-vertex deformation.

For each scene and gradient-noise level σ, the dynamic stage fits the scene's ground-truth
motion from its reference views with the reference guidance, whose gradient w.r.t. the
rendered frames gets σ·N(0,1) noise per pixel (``ReferenceGuidanceConfig.noise_sigma``)
— a stand-in for the noisy, spatially inconsistent gradients of score distillation. The
variants share seeds, cameras and step budget:

    vertex    free per-vertex offsets (Var-A) with L-SR (ARAP), smoothness and dof
    jdf       Jacobian field + Poisson + rigid, no LGSR (smoothness and dof only)
    jdf+gsr   ... plus G-SR
    jdf+lsr   ... plus L-SR
    jdf+lgsr  ... plus both: the full method

Each run is scored against the ground truth with geometry/metrics.py: Chamfer distance,
flipped-face fraction, self-intersecting face fraction, edge-length distortion and
temporal jitter (means over frames).

Usage::

    python benchmarks/noisy_guidance.py --quick --json bench.json      # a few minutes
    python benchmarks/noisy_guidance.py                                # the full budget
    python benchmarks/noisy_guidance.py --mesh bunny.obj --motion twist --quick
    python benchmarks/noisy_guidance.py --set lr_vertex_offsets=0.002  # any stage field

Prints a markdown table: one row per scene, σ and variant, plus per scene the unmoved
mesh (variant ``static``) and the ground truth itself (``truth``), both with σ null.
``--json FILE`` writes the list of records ``{"scene", "variant", "sigma", "chamfer",
"flipped_fraction", "self_intersection_fraction", "edge_distortion", "jitter"}`` (runs
also carry "vertex_error", "skipped_steps", "seconds").
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import torch

from textmesh4d.config import apply_overrides
from textmesh4d.dynamic.motions import MOTIONS
from textmesh4d.dynamic.scenes import SCENES, Scene, load_scene, scene_from_mesh
from textmesh4d.dynamic.stage import DynamicStage, DynamicStageConfig
from textmesh4d.fileio import write_json
from textmesh4d.geometry.mesh import load_mesh
from textmesh4d.geometry.metrics import MetricsConfig, sequence_metrics
from textmesh4d.guidance.reference import ReferenceGuidance, ReferenceGuidanceConfig

VARIANTS = ("vertex", "jdf", "jdf+gsr", "jdf+lsr", "jdf+lgsr")
"""The compared deformation models, in table order."""
SIGMAS = {"0": 0.0, "low": 1.0, "high": 4.0}
"""Gradient-noise levels σ, in units of the per-element loss derivative (reference.py)."""
METRICS = ("chamfer", "flipped_fraction", "self_intersection_fraction", "edge_distortion", "jitter")
"""Metric columns: each the mean over frames of geometry/metrics.py's per-frame value."""


@dataclasses.dataclass
class Budget:
    """Size of one benchmark run."""

    frames: int
    steps: int
    resolution: int
    reference_resolution: int
    views_per_step: int


FULL = Budget(frames=12, steps=300, resolution=64, reference_resolution=96, views_per_step=2)
QUICK = Budget(frames=6, steps=100, resolution=48, reference_resolution=64, views_per_step=2)


def variant_config(variant: str, base: DynamicStageConfig) -> DynamicStageConfig:
    """The stage config of ``variant`` on top of ``base`` (same budget, seeds and weights)."""
    if variant == "vertex":
        return dataclasses.replace(base, deformation="vertex", use_gsr=False, use_lsr=True)
    gsr, lsr = {
        "jdf": (False, False),
        "jdf+gsr": (True, False),
        "jdf+lsr": (False, True),
        "jdf+lgsr": (True, True),
    }[variant]
    return dataclasses.replace(base, deformation="jacobian", use_gsr=gsr, use_lsr=lsr)


def run_one(
    scene: Scene, variant: str, sigma: float, base: DynamicStageConfig, budget: Budget, seed: int
) -> dict:
    """Fit ``scene`` with ``variant`` under noise ``sigma``; the record of its metrics."""
    mesh = scene.mesh
    guidance = ReferenceGuidance.from_sequence(
        scene.gt_frames, mesh.faces, scene.cameras(budget.reference_resolution),
        uvs=mesh.uvs, uv_faces=mesh.uv_faces, texture=mesh.texture, vertex_colors=mesh.vertex_colors,
        config=ReferenceGuidanceConfig(noise_sigma=sigma, seed=seed),
    )  # fmt: skip
    cfg = variant_config(variant, base)
    start = time.perf_counter()
    result = DynamicStage(mesh, guidance, cfg).run(progress=False)
    seconds = time.perf_counter() - start
    metrics = sequence_metrics(
        result.frames,
        mesh.vertices,
        mesh.faces,
        scene.gt_frames,
        config=MetricsConfig(num_samples=5000, seed=seed),
    )
    record = {"scene": scene.name, "variant": variant, "sigma": sigma}
    record |= {name: metrics[f"{name}_mean"] for name in METRICS}
    record |= {
        "vertex_error": metrics["vertex_error_mean"],
        "skipped_steps": result.skipped_steps,
        "seconds": seconds,
    }
    return record


def reference_records(scene: Scene) -> list[dict]:
    """Rows to read the others against: the unmoved canonical mesh (``static``, the Chamfer
    to beat) and the ground truth itself (``truth``: its own distortion and jitter)."""
    mesh = scene.mesh
    rows = []
    for name, frames in (
        ("static", mesh.vertices.expand(scene.num_frames, -1, -1)),
        ("truth", scene.gt_frames),
    ):
        cfg = MetricsConfig(num_samples=5000)
        metrics = sequence_metrics(frames, mesh.vertices, mesh.faces, scene.gt_frames, config=cfg)
        rows.append(
            {"scene": scene.name, "variant": name, "sigma": None}
            | {n: metrics[f"{n}_mean"] for n in METRICS}
        )
    return rows


def markdown_table(records: list[dict]) -> str:
    """One row per record: scene, σ, variant and the metric columns."""
    head = "| scene | σ | variant | " + " | ".join(METRICS) + " |"
    rule = "|" + "---|" * (3 + len(METRICS))
    rows = [head, rule]
    for r in records:
        sigma = "–" if r["sigma"] is None else f"{r['sigma']:g}"
        cells = [f"{r[m]:.3g}" if isinstance(r[m], float) else "–" for m in METRICS]
        rows.append(f"| {r['scene']} | {sigma} | {r['variant']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--scenes", default=",".join(SCENES), help="comma-separated built-in scenes"
    )
    parser.add_argument(
        "--mesh", type=Path, help="benchmark this mesh (animated by --motion) instead of the scenes"
    )
    parser.add_argument(
        "--motion", default="bend", choices=MOTIONS, help="procedural motion for --mesh"
    )
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated variants")
    parser.add_argument(
        "--sigmas", default=",".join(SIGMAS), help="noise levels: 0, low, high or numbers"
    )
    parser.add_argument(
        "--quick", action="store_true", help="reduced budget (a few minutes on CPU)"
    )
    parser.add_argument("--steps", type=int, help="override the budget's steps")
    parser.add_argument("--frames", type=int, help="override the budget's frames")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], help="stage config key=value"
    )
    parser.add_argument("--json", type=Path, help="write the records to this file")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    budget = QUICK if args.quick else FULL
    budget = dataclasses.replace(
        budget, steps=args.steps or budget.steps, frames=args.frames or budget.frames
    )
    base = DynamicStageConfig(
        num_frames=budget.frames, steps=budget.steps, resolution=budget.resolution,
        views_per_step=budget.views_per_step, seed=args.seed,
    )  # fmt: skip
    base = apply_overrides(base, args.overrides)
    if args.mesh is not None:
        scenes = [scene_from_mesh(load_mesh(args.mesh), args.motion, budget.frames)]
    else:
        scenes = [load_scene(name, budget.frames) for name in args.scenes.split(",")]
    sigmas = [SIGMAS[s] if s in SIGMAS else float(s) for s in args.sigmas.split(",")]
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        parser.error(f"unknown variant {unknown[0]} (known: {', '.join(VARIANTS)})")

    records: list[dict] = []
    total = len(scenes) * len(sigmas) * len(variants)
    done = 0
    for scene in scenes:
        records.extend(reference_records(scene))
        for sigma in sigmas:
            for variant in variants:
                record = run_one(scene, variant, sigma, base, budget, args.seed)
                records.append(record)
                done += 1
                print(
                    f"[{done}/{total}] {scene.name} σ={sigma:g} {variant}: chamfer {record['chamfer']:.3g}, "
                    f"flipped {record['flipped_fraction']:.3g}, {record['seconds']:.0f} s",
                    file=sys.stderr,
                    flush=True,
                )
    print(markdown_table(records))
    if args.json is not None:
        write_json(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
