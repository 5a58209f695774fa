"""Geometry: meshes, differential operators, the Poisson solver, the Jacobian deformation
field, regularizers and metrics. Imports no renderer and no guidance.

Public API::

    from textmesh4d.geometry import load_mesh, PoissonSolver
    mesh = load_mesh(path)                  # .vertices (V,3) float32, .faces (F,3) int64
    solver = PoissonSolver(mesh.vertices, mesh.faces)
    J = solver.jacobians(vertices)          # (..., F, 3, 3)
    V = solver.solve(J)                     # (..., V, 3)
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "Mesh": "mesh",
    "MeshReport": "mesh",
    "Normalization": "mesh",
    "load_mesh": "mesh",
    "PoissonSolver": "poisson",
    "JacobianDeformationField": "jacobian_field",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    # Lazy: `import textmesh4d.geometry` stays cheap and sub-modules load on first use.
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
