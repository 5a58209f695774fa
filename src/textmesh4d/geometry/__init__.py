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

from textmesh4d.lazy import lazy_exports

_EXPORTS = {
    "Mesh": "mesh",
    "MeshReport": "mesh",
    "Normalization": "mesh",
    "load_mesh": "mesh_io",
    "normalize_mesh": "mesh",
    "save_obj": "mesh_io",
    "mesh_summary": "mesh",
    "PoissonSolver": "poisson",
    "JacobianDeformationField": "jacobian_field",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
