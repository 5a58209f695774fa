"""textmesh4d: text-to-4D mesh generation (TextMesh4D).

A 4D mesh is one textured triangle mesh whose vertices move over L frames while faces,
UVs and texture stay fixed. See ``geometry`` (mesh I/O, Poisson solver, Jacobian
deformation field), ``render`` (differentiable rasterizer), ``guidance`` (score
distillation and reference guidance), ``static`` and ``dynamic`` (the two stages) and
``export`` (glTF, USD, OBJ sequences, previews).
"""

__version__ = "0.1.0"
