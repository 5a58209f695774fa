"""``deformation="vertex"`` (Var-A of the ablation): free per-vertex offsets, V_i = V_s + O_i.

Terms: the smoothness of the offsets along the window's chain,
``1/n Σ ‖O_i − O_{i+1}‖₁/|V|``; G-SR needs Jacobians and does not apply.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

from textmesh4d.dynamic.deformations.base import (
    Deformation,
    canonical_vertices,
    frame_views,
    gather,
)
from textmesh4d.dynamic.windows import Window
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.regularizers import offset_smoothness_loss

if TYPE_CHECKING:
    from textmesh4d.dynamic.stage import DynamicStageConfig


class VertexDeformation(Deformation):
    """Per-frame per-vertex offsets O_i (L,V,3) (module docstring)."""

    name = "vertex"

    def __init__(
        self, mesh: Mesh, config: DynamicStageConfig, static_offsets: Tensor | None = None
    ) -> None:
        self.config = config
        self.canonical = canonical_vertices(mesh.vertices, mesh.faces, static_offsets)
        self.vertex_offsets = torch.zeros(
            config.num_frames, *mesh.vertices.shape, dtype=mesh.vertices.dtype,
            device=mesh.vertices.device,
        )  # fmt: skip
        """(L,V,3) the current offsets of every frame."""
        self.views = frame_views(self.vertex_offsets)

    @property
    def num_frames(self) -> int:
        return int(self.vertex_offsets.shape[0])

    def frames(self, indices: Tensor | None = None) -> Tensor:
        idx = self.frame_indices(indices)
        return self.canonical + gather(self.views, idx)

    def param_groups(self) -> list[dict]:
        lr = self.config.lr_vertex_offsets
        return [{"params": self.views, "lr": lr, "name": "vertex_offsets"}]

    def smoothness(self, window: Window, frames: Tensor) -> Tensor:
        offsets = gather(self.views, window.chain, window.in_window)
        return offset_smoothness_loss(offsets, count=window.pairs_total)

    def state_dict(self) -> dict:
        return {"vertex_offsets": self.vertex_offsets.detach().clone()}

    def load_state_dict(self, state: dict) -> None:
        with torch.no_grad():
            self.vertex_offsets.copy_(state["vertex_offsets"])
