"""The dynamic stage: animate a canonical textured mesh under a guidance.

Public API::

    from textmesh4d.dynamic import DynamicStage, DynamicStageConfig, load_scene, apply_motion
    scene = load_scene("flag", num_frames=12)        # mesh, gt_frames (L,V,3), cameras(...)
    frames = apply_motion(vertices, "bend", 12, 1.0)  # procedural motions: bend, twist, wave, hop
    result = DynamicStage(mesh, guidance, DynamicStageConfig()).run()   # result.frames (L,V,3)
"""

from __future__ import annotations

from textmesh4d.lazy import lazy_exports

_EXPORTS = {
    "DynamicStage": "stage",
    "DynamicStageConfig": "stage",
    "DynamicResult": "stage",
    "Scene": "scenes",
    "SCENES": "scenes",
    "load_scene": "scenes",
    "scene_from_mesh": "scenes",
    "MOTIONS": "motions",
    "apply_motion": "motions",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
