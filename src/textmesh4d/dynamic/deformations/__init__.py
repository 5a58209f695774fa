"""The dynamic stage's deformations behind one interface (:class:`Deformation`).

``build_deformation(mesh, config, static_offsets)`` makes the one ``config.deformation``
names: ``jacobian`` (:class:`JacobianDeformation`, the method), ``vertex``
(:class:`VertexDeformation`, Var-A) or ``rig`` (:class:`HandleRigDeformation`, Var-B). A
new deformation is one new module here and one entry in :data:`DEFORMATIONS`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torch import Tensor

from textmesh4d.dynamic.deformations.base import Deformation, LossTerm
from textmesh4d.dynamic.deformations.jacobian import JacobianDeformation
from textmesh4d.dynamic.deformations.rig import HandleRigDeformation
from textmesh4d.dynamic.deformations.vertex import VertexDeformation
from textmesh4d.errors import ConfigError
from textmesh4d.geometry.mesh import Mesh

if TYPE_CHECKING:
    from textmesh4d.dynamic.stage import DynamicStageConfig

DEFORMATIONS: dict[str, type[Deformation]] = {
    cls.name: cls for cls in (JacobianDeformation, VertexDeformation, HandleRigDeformation)
}
"""``DynamicStageConfig.deformation`` value → its class."""


def build_deformation(
    mesh: Mesh, config: DynamicStageConfig, static_offsets: Tensor | None = None
) -> Deformation:
    """The deformation ``config.deformation`` of ``mesh`` for ``config.num_frames`` frames."""
    if config.deformation not in DEFORMATIONS:
        known = ", ".join(DEFORMATIONS)
        raise ConfigError(f"unknown deformation {config.deformation!r} (known: {known})")
    return DEFORMATIONS[config.deformation](mesh, config, static_offsets)


__all__ = [
    "DEFORMATIONS",
    "Deformation",
    "HandleRigDeformation",
    "JacobianDeformation",
    "LossTerm",
    "VertexDeformation",
    "build_deformation",
]
