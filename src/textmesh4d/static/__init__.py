"""The static stage: NeuS fields and volume rendering, marching cubes, Jacobian refinement,
UV atlas and texture baking. Imports geometry, render and guidance; nothing after them.

Public API::

    from textmesh4d.static import StaticStage, StaticStageConfig
    result = StaticStage(config, guidance_3d, guidance_2d).run()   # result.mesh: V_s, F, UVs, texture
"""

from __future__ import annotations

from textmesh4d.lazy import lazy_exports

_EXPORTS = {
    "NeuS": "neus",
    "NeuSConfig": "neus",
    "MarchingCubesConfig": "marching_cubes",
    "extract_mesh": "marching_cubes",
    "JacobianRefiner": "refine",
    "RefineConfig": "refine",
    "TextureConfig": "texture",
    "bake_texture": "texture",
    "uv_atlas": "texture",
    "StaticStage": "stage",
    "StaticStageConfig": "stage",
    "StaticResult": "stage",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
