"""Noisy-guidance benchmark: face-domain deformation with LGSR against per-vertex deformation.

For each scene, gradient-noise level σ and noise kind, the dynamic stage fits the scene's
ground-truth motion from its reference views with the reference guidance, whose gradient
w.r.t. the rendered frames gets noise of per-pixel std σ (``ReferenceGuidanceConfig``'s
``noise_sigma`` and ``noise``: ``pixel``, independent per pixel; ``latent``, correlated
over 8×8-pixel cells like score distillation's gradient; ``low-frequency``, over 32×32)
— a stand-in for the noisy, spatially inconsistent gradients of score distillation. σ = 0
runs once per variant (no noise, no kind). The variants share seeds, cameras and step
budget:

    vertex    free per-vertex offsets (Var-A) with L-SR (ARAP), smoothness and dof
    rig       rigid handles + skinning weights (Var-B) with L-SR, smoothness and dof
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
    python benchmarks/noisy_guidance.py --quick --noise pixel,latent,low-frequency
    python benchmarks/noisy_guidance.py --quick --sigmas high --noise latent --sheet sheets/

Prints a markdown table: one row per scene, σ, noise kind and variant, plus per scene the
unmoved mesh (variant ``static``) and the ground truth itself (``truth``), both with σ and
noise null. ``--json FILE`` writes the list of records ``{"scene", "variant", "sigma",
"noise", "chamfer", "flipped_fraction", "self_intersection_fraction", "edge_distortion",
"jitter"}`` (runs also carry "vertex_error", "skipped_steps", "seconds").

``--sheet DIR`` writes, per scene and (σ, noise) setting, ``DIR/<scene>_s<σ>_<noise>.png``:
rows truth, vertex, rig, jdf, jdf+lgsr (those that ran), columns a few frames, one
reference view rendered by the project's renderer with flat shading (folds show as
facets), faces whose normal points away from the ground truth's in red.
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
from textmesh4d.guidance.noise import NOISE_KINDS
from textmesh4d.guidance.reference import ReferenceGuidance, ReferenceGuidanceConfig

VARIANTS = ("vertex", "rig", "jdf", "jdf+gsr", "jdf+lsr", "jdf+lgsr")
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
    if variant in ("vertex", "rig"):
        return dataclasses.replace(base, deformation=variant, use_gsr=False, use_lsr=True)
    gsr, lsr = {
        "jdf": (False, False),
        "jdf+gsr": (True, False),
        "jdf+lsr": (False, True),
        "jdf+lgsr": (True, True),
    }[variant]
    return dataclasses.replace(base, deformation="jacobian", use_gsr=gsr, use_lsr=lsr)


def run_one(
    scene: Scene,
    variant: str,
    sigma: float,
    base: DynamicStageConfig,
    budget: Budget,
    seed: int,
    noise: str = "pixel",
) -> tuple[dict, torch.Tensor]:
    """Fit ``scene`` with ``variant`` under noise ``sigma`` of kind ``noise``: the record of
    its metrics and the fitted frames (L,V,3)."""
    mesh = scene.mesh
    guidance = ReferenceGuidance.from_sequence(
        scene.gt_frames, mesh.faces, scene.cameras(budget.reference_resolution),
        uvs=mesh.uvs, uv_faces=mesh.uv_faces, texture=mesh.texture, vertex_colors=mesh.vertex_colors,
        config=ReferenceGuidanceConfig(noise_sigma=sigma, noise=noise, seed=seed),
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
    record = {
        "scene": scene.name,
        "variant": variant,
        "sigma": sigma,
        "noise": noise if sigma > 0 else None,
    }
    record |= {name: metrics[f"{name}_mean"] for name in METRICS}
    record |= {
        "vertex_error": metrics["vertex_error_mean"],
        "skipped_steps": result.skipped_steps,
        "seconds": seconds,
    }
    return record, result.frames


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
            {"scene": scene.name, "variant": name, "sigma": None, "noise": None}
            | {n: metrics[f"{n}_mean"] for n in METRICS}
        )
    return rows


def markdown_table(records: list[dict]) -> str:
    """One row per record: scene, σ, noise kind, variant and the metric columns."""
    head = "| scene | σ | noise | variant | " + " | ".join(METRICS) + " |"
    rule = "|" + "---|" * (4 + len(METRICS))
    rows = [head, rule]
    for r in records:
        sigma = "–" if r["sigma"] is None else f"{r['sigma']:g}"
        noise = r.get("noise") or "–"
        cells = [f"{r[m]:.3g}" if isinstance(r[m], float) else "–" for m in METRICS]
        rows.append(
            f"| {r['scene']} | {sigma} | {noise} | {r['variant']} | " + " | ".join(cells) + " |"
        )
    return "\n".join(rows)


def settings(sigmas: list[float], noises: list[str]) -> list[tuple[float, str]]:
    """The (σ, noise kind) pairs to run: σ = 0 once (kind ``pixel``, unused), others × kinds."""
    out = [(0.0, "pixel")] if 0.0 in sigmas else []
    return out + [(s, k) for s in sigmas if s > 0 for k in noises]


SHEET_ROWS = ("truth", "vertex", "rig", "jdf", "jdf+lgsr")
"""Rows of an ablation sheet, top to bottom (variants that did not run are left out)."""
SHEET_FRAMES = 4
"""Columns of an ablation sheet: frames at phases (j + 1/2)/4 of the loop."""
SHEET_CELL = 160
"""Pixels per sheet cell (square)."""
SHEET_LABEL = (96, 20)
"""Width of the row-label strip and height of the column-label strip, pixels."""
SHEET_VIEW = 1
"""Reference view of the sheets (azimuth 45° on the built-in orbit)."""


def sheet_size(rows: int, columns: int) -> tuple[int, int]:
    """(width, height) in pixels of a sheet with ``rows`` rows and ``columns`` frames."""
    return SHEET_LABEL[0] + columns * SHEET_CELL, SHEET_LABEL[1] + rows * SHEET_CELL


def shaded_frames(frames: torch.Tensor, truth: torch.Tensor, faces: torch.Tensor, scene: Scene):
    """Flat-shaded renders (L,H,W,3) of ``frames (L,V,3)``: two-sided Lambert per face,
    gray where the face normal agrees with the ground truth's (``truth (L,V,3)``), red where
    it points away (a flipped face)."""
    from textmesh4d.geometry.operators import face_normals
    from textmesh4d.render import render

    length, nf = frames.shape[0], faces.shape[0]
    cams = scene.cameras(SHEET_CELL)[SHEET_VIEW]
    normals = torch.stack([face_normals(f, faces) for f in frames.double()])
    reference = torch.stack([face_normals(f, faces) for f in truth.double()])
    flipped = (normals * reference).sum(-1) < 0  # (L,F)
    eye = cams.c2w[0, :3, 3].double()
    light = torch.nn.functional.normalize(eye + torch.tensor([0.0, 1.0, 0.0]).double(), dim=0)
    lit = 0.25 + 0.75 * (normals @ light).abs()  # (L,F)
    base = torch.where(
        flipped[..., None],
        torch.tensor([0.9, 0.12, 0.1]).double(),
        torch.tensor([0.78, 0.8, 0.84]).double(),
    )
    colors = (base * lit[..., None]).float().repeat_interleave(3, 1)  # (L,3F,3)
    corners = frames[:, faces.reshape(-1)]  # (L,3F,3): every face its own corners
    split = torch.arange(3 * nf).reshape(nf, 3)
    with torch.no_grad():
        out = render(corners, split, cams.repeat_interleave(length), vertex_colors=colors)
    return out.rgb


def write_sheet(path: Path, scene: Scene, fitted: dict[str, torch.Tensor]) -> Path:
    """The ablation sheet of one scene and setting (rows :data:`SHEET_ROWS`) as a PNG."""
    import numpy as np
    from PIL import Image, ImageDraw

    from textmesh4d.fileio import write_with

    rows = [("truth", scene.gt_frames)] + [(v, fitted[v]) for v in SHEET_ROWS[1:] if v in fitted]
    length = scene.num_frames
    columns = sorted(
        {min(length - 1, int((j + 0.5) * length / SHEET_FRAMES)) for j in range(SHEET_FRAMES)}
    )
    width, height = sheet_size(len(rows), len(columns))
    sheet = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for c, frame in enumerate(columns):
        draw.text((SHEET_LABEL[0] + c * SHEET_CELL + 4, 4), f"frame {frame}", fill=(0, 0, 0))
    for r, (name, frames) in enumerate(rows):
        images = shaded_frames(frames[columns], scene.gt_frames[columns], scene.mesh.faces, scene)
        y = SHEET_LABEL[1] + r * SHEET_CELL
        draw.text((4, y + SHEET_CELL // 2 - 6), name, fill=(0, 0, 0))
        for c in range(len(columns)):
            pixels = (images[c].clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
            sheet.paste(
                Image.fromarray(np.ascontiguousarray(pixels)), (SHEET_LABEL[0] + c * SHEET_CELL, y)
            )
    return write_with(path, lambda tmp: sheet.save(tmp, format="PNG"))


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
        "--noise", default="pixel", help=f"comma-separated noise kinds ({', '.join(NOISE_KINDS)})"
    )
    parser.add_argument(
        "--quick", action="store_true", help="reduced budget (a few minutes on CPU)"
    )
    parser.add_argument("--sheet", type=Path, help="write the ablation sheets (PNGs) here")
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
    noises = args.noise.split(",")
    if any(k not in NOISE_KINDS for k in noises):
        parser.error(f"unknown noise kind in {args.noise} (known: {', '.join(NOISE_KINDS)})")

    records: list[dict] = []
    runs = settings(sigmas, noises)
    total = len(scenes) * len(runs) * len(variants)
    done = 0
    start = time.perf_counter()
    for scene in scenes:
        records.extend(reference_records(scene))
        for sigma, noise in runs:
            fitted: dict[str, torch.Tensor] = {}
            for variant in variants:
                record, frames = run_one(scene, variant, sigma, base, budget, args.seed, noise)
                records.append(record)
                fitted[variant] = frames
                done += 1
                kind = f" {noise}" if sigma > 0 else ""
                print(
                    f"[{done}/{total}] {scene.name} σ={sigma:g}{kind} {variant}: "
                    f"chamfer {record['chamfer']:.3g}, flipped {record['flipped_fraction']:.3g}, "
                    f"{record['seconds']:.0f} s",
                    file=sys.stderr,
                    flush=True,
                )
            if args.sheet is not None:
                name = f"{scene.name.replace(':', '-')}_s{sigma:g}_{noise if sigma > 0 else 'none'}"
                write_sheet(args.sheet / f"{name}.png", scene, fitted)
    print(f"{total} runs in {time.perf_counter() - start:.0f} s", file=sys.stderr)
    print(markdown_table(records))
    if args.json is not None:
        write_json(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
