"""The dynamic stage: animate a canonical textured mesh under a guidance.

Public API::

    from textmesh4d.dynamic import DynamicStage, DynamicStageConfig, load_scene, apply_motion
    scene = load_scene("flag", num_frames=12)        # mesh, gt_frames (L,V,3), cameras(...)
    frames = apply_motion(vertices, "bend", 12, 1.0)  # procedural motions: bend, twist, wave, hop
    result = DynamicStage(mesh, guidance, DynamicStageConfig()).run()   # result.frames (L,V,3)
    cfg = DynamicStageConfig(num_frames=48, window=12, loop=True)        # windows of a cycle
"""

from __future__ import annotations

from textmesh4d.lazy import lazy_exports

_EXPORTS = {
    "DynamicStage": "stage",
    "DynamicStageConfig": "stage",
    "DynamicResult": "stage",
    "Deformation": "deformations",
    "build_deformation": "deformations",
    "WindowSampler": "windows",
    "make_window": "windows",
    "Scene": "scenes",
    "SCENES": "scenes",
    "load_scene": "scenes",
    "scene_from_mesh": "scenes",
    "MOTIONS": "motions",
    "apply_motion": "motions",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
